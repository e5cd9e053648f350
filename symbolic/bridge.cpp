// The bridge: Pinocchio's rigid-body algorithms evaluated on casadi::SX.
//
// The PyPI wheel of Pinocchio has no `pinocchio.casadi` module, but the libpinocchio wheel ships
// the C++ headers, and the casadi wheel ships libcasadi with its headers. This translation unit
// instantiates Pinocchio's templates for casadi::SX and hands the resulting expressions back to
// Python as serialized casadi Functions (casadi.Function.deserialize reads them).
//
// Only headers of Pinocchio are used; nothing here links Pinocchio's compiled libraries.
// The model arrives as plain data: its joint tree (types, axes, parents) plus one casadi Function
// `fields(p)` that yields every numeric field of the model (joint placements, body inertias, the
// tip frame placement, gravity) from the parameter vector p. A baked model passes a Function of
// no inputs; a parametric one passes a Function of p, so that masses, lengths and gravity stay
// symbols in the derived dynamics.

#include <pinocchio/autodiff/casadi.hpp>

#include <pinocchio/multibody/model.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/energy.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <nanobind/nanobind.h>
#include <nanobind/stl/map.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <map>
#include <stdexcept>
#include <string>
#include <vector>

namespace nb = nanobind;

namespace oscarm
{
  // Only the joints a prismatic base and a serial arm need. Pinocchio's generic joint requires a
  // mimic joint in the variant; keeping the rest out halves the template instantiation time.
  template<typename _Scalar, int _Options>
  struct JointCollectionTpl
  {
    typedef _Scalar Scalar;
    enum
    {
      Options = _Options
    };

    typedef pinocchio::JointModelRevoluteTpl<Scalar, Options, 0> JointModelRX;
    typedef pinocchio::JointModelRevoluteTpl<Scalar, Options, 1> JointModelRY;
    typedef pinocchio::JointModelRevoluteTpl<Scalar, Options, 2> JointModelRZ;
    typedef pinocchio::JointModelRevoluteUnalignedTpl<Scalar, Options> JointModelRevoluteUnaligned;
    typedef pinocchio::JointModelPrismaticTpl<Scalar, Options, 0> JointModelPX;
    typedef pinocchio::JointModelPrismaticTpl<Scalar, Options, 1> JointModelPY;
    typedef pinocchio::JointModelPrismaticTpl<Scalar, Options, 2> JointModelPZ;
    typedef pinocchio::JointModelPrismaticUnalignedTpl<Scalar, Options> JointModelPrismaticUnaligned;
    typedef pinocchio::JointModelMimicTpl<Scalar, Options, ::oscarm::JointCollectionTpl>
      JointModelMimic;

    typedef boost::variant<
      JointModelRX,
      JointModelRY,
      JointModelRZ,
      JointModelRevoluteUnaligned,
      JointModelPX,
      JointModelPY,
      JointModelPZ,
      JointModelPrismaticUnaligned,
      boost::recursive_wrapper<JointModelMimic>>
      JointModelVariant;

    typedef pinocchio::JointDataRevoluteTpl<Scalar, Options, 0> JointDataRX;
    typedef pinocchio::JointDataRevoluteTpl<Scalar, Options, 1> JointDataRY;
    typedef pinocchio::JointDataRevoluteTpl<Scalar, Options, 2> JointDataRZ;
    typedef pinocchio::JointDataRevoluteUnalignedTpl<Scalar, Options> JointDataRevoluteUnaligned;
    typedef pinocchio::JointDataPrismaticTpl<Scalar, Options, 0> JointDataPX;
    typedef pinocchio::JointDataPrismaticTpl<Scalar, Options, 1> JointDataPY;
    typedef pinocchio::JointDataPrismaticTpl<Scalar, Options, 2> JointDataPZ;
    typedef pinocchio::JointDataPrismaticUnalignedTpl<Scalar, Options> JointDataPrismaticUnaligned;
    typedef pinocchio::JointDataMimicTpl<Scalar, Options, ::oscarm::JointCollectionTpl>
      JointDataMimic;

    typedef boost::variant<
      JointDataRX,
      JointDataRY,
      JointDataRZ,
      JointDataRevoluteUnaligned,
      JointDataPX,
      JointDataPY,
      JointDataPZ,
      JointDataPrismaticUnaligned,
      boost::recursive_wrapper<JointDataMimic>>
      JointDataVariant;
  };

  typedef casadi::SX SX;
  typedef pinocchio::ModelTpl<SX, 0, JointCollectionTpl> Model;
  typedef pinocchio::DataTpl<SX, 0, JointCollectionTpl> Data;
  typedef Model::JointModel JointModel;
  typedef Model::SE3 SE3;
  typedef Model::Inertia Inertia;
  typedef Model::Frame Frame;
  typedef Eigen::Matrix<SX, Eigen::Dynamic, 1> VectorSX;
  typedef Eigen::Matrix<SX, Eigen::Dynamic, Eigen::Dynamic> MatrixSX;
  typedef Eigen::Matrix<SX, 3, 1> Vector3SX;
  typedef Eigen::Matrix<SX, 3, 3> Matrix3SX;

  // Number of scalars `fields(p)` yields for each joint, for the tip frame, and for gravity.
  constexpr int kPlacementFields = 12; // rotation (column-major 3x3) then translation
  constexpr int kInertiaFields = 10;   // mass, lever (3), rotational inertia at the CoM (6)
  constexpr int kFieldsPerJoint = kPlacementFields + kInertiaFields;

  SE3 placement_from(const SX & f, casadi_int at)
  {
    Matrix3SX R;
    Vector3SX t;
    for (int c = 0; c < 3; ++c)
      for (int r = 0; r < 3; ++r)
        R(r, c) = f(at + 3 * c + r);
    for (int i = 0; i < 3; ++i)
      t(i) = f(at + 9 + i);
    return SE3(R, t);
  }

  Inertia inertia_from(const SX & f, casadi_int at)
  {
    Vector3SX lever;
    for (int i = 0; i < 3; ++i)
      lever(i) = f(at + 1 + i);
    // Pinocchio's Symmetric3 order: xx, xy, yy, xz, yz, zz.
    typename Inertia::Symmetric3 I;
    I.data() << f(at + 4), f(at + 5), f(at + 6), f(at + 7), f(at + 8), f(at + 9);
    return Inertia(f(at), lever, I);
  }

  JointModel joint_from(const std::string & type, const std::vector<double> & axis)
  {
    typedef JointCollectionTpl<SX, 0> JC;
    if (type == "RX")
      return JC::JointModelRX();
    if (type == "RY")
      return JC::JointModelRY();
    if (type == "RZ")
      return JC::JointModelRZ();
    if (type == "PX")
      return JC::JointModelPX();
    if (type == "PY")
      return JC::JointModelPY();
    if (type == "PZ")
      return JC::JointModelPZ();
    if (axis.size() != 3)
      throw std::invalid_argument("joint of type " + type + " needs a 3-vector axis");
    Vector3SX a;
    a << SX(axis[0]), SX(axis[1]), SX(axis[2]);
    if (type == "RevoluteUnaligned")
      return JC::JointModelRevoluteUnaligned(a);
    if (type == "PrismaticUnaligned")
      return JC::JointModelPrismaticUnaligned(a);
    throw std::invalid_argument(
      "unsupported joint type '" + type
      + "' (the bridge supports RX, RY, RZ, PX, PY, PZ, RevoluteUnaligned, PrismaticUnaligned)");
  }

  SX to_casadi(const MatrixSX & m)
  {
    SX out = SX::zeros(m.rows(), m.cols());
    for (Eigen::Index r = 0; r < m.rows(); ++r)
      for (Eigen::Index c = 0; c < m.cols(); ++c)
        out(r, c) = m(r, c);
    return out;
  }

  SX to_casadi(const VectorSX & v)
  {
    SX out = SX::zeros(v.size(), 1);
    for (Eigen::Index i = 0; i < v.size(); ++i)
      out(i) = v(i);
    return out;
  }

  VectorSX to_eigen(const SX & s)
  {
    VectorSX out(s.size1());
    for (casadi_int i = 0; i < s.size1(); ++i)
      out(i) = s(i);
    return out;
  }

  // Derive every term of the dynamics and return each as a serialized casadi Function.
  std::map<std::string, std::string> derive(
    const std::vector<std::string> & joint_types,
    const std::vector<std::vector<double>> & joint_axes,
    const std::vector<int> & parents,
    const std::vector<std::string> & joint_names,
    int tip_parent_joint,
    const std::string & tip_frame_name,
    const std::string & fields_serialized)
  {
    const std::size_t njoints = joint_types.size();
    if (joint_axes.size() != njoints || parents.size() != njoints || joint_names.size() != njoints)
      throw std::invalid_argument("joint_types, joint_axes, parents and joint_names differ in length");
    if (tip_parent_joint < 0 || tip_parent_joint > static_cast<int>(njoints))
      throw std::invalid_argument("tip_parent_joint out of range");

    casadi::Function fields_fn = casadi::Function::deserialize(fields_serialized);
    const casadi_int nparam = fields_fn.n_in() == 0 ? 0 : fields_fn.nnz_in(0);
    const SX p = SX::sym("p", nparam);
    const std::vector<SX> fields_out =
      nparam == 0 ? fields_fn(std::vector<SX>{}) : fields_fn(std::vector<SX>{p});
    const SX f = fields_out.at(0);
    const casadi_int expected = static_cast<casadi_int>(kFieldsPerJoint * njoints + kPlacementFields + 3);
    if (f.numel() != expected)
      throw std::invalid_argument(
        "fields(p) yields " + std::to_string(f.numel()) + " values, expected "
        + std::to_string(expected));

    Model model;
    for (std::size_t j = 0; j < njoints; ++j)
    {
      const int parent = parents[j];
      if (parent < 0 || parent > static_cast<int>(j))
        throw std::invalid_argument("joint " + joint_names[j] + " has an invalid parent index");
      const casadi_int at = static_cast<casadi_int>(kFieldsPerJoint * j);
      const auto id = model.addJoint(
        static_cast<pinocchio::JointIndex>(parent), joint_from(joint_types[j], joint_axes[j]),
        placement_from(f, at), joint_names[j]);
      model.appendBodyToJoint(id, inertia_from(f, at + kPlacementFields), SE3::Identity());
    }
    const casadi_int tip_at = static_cast<casadi_int>(kFieldsPerJoint * njoints);
    const auto tip_id = model.addFrame(
      Frame(
        tip_frame_name, static_cast<pinocchio::JointIndex>(tip_parent_joint), 0,
        placement_from(f, tip_at), pinocchio::OP_FRAME),
      false);
    const casadi_int g_at = tip_at + kPlacementFields;
    model.gravity.linear() << f(g_at), f(g_at + 1), f(g_at + 2);

    Data data(model);
    const casadi_int nq = model.nq, nv = model.nv;
    const SX q = SX::sym("q", nq), v = SX::sym("v", nv), a = SX::sym("a", nv),
             tau = SX::sym("tau", nv);
    const VectorSX q_e = to_eigen(q), v_e = to_eigen(v), a_e = to_eigen(a), tau_e = to_eigen(tau);

    std::map<std::string, std::string> out;
    auto emit = [&](
                  const std::string & name, std::vector<SX> in, std::vector<std::string> in_names,
                  const std::vector<SX> & res, const std::vector<std::string> & res_names) {
      if (nparam > 0)
      {
        in.push_back(p);
        in_names.push_back("p");
      }
      out[name] = casadi::Function(name, in, res, in_names, res_names).serialize();
    };

    // crba fills the upper triangle only. World frames: M alone would be shorter in local ones
    // (54 instead of 68 instructions), but `terms` shares the world-frame placements with the
    // Jacobians and grows (326 -> 335).
    pinocchio::crba(model, data, q_e, pinocchio::Convention::WORLD);
    MatrixSX M = data.M;
    M.template triangularView<Eigen::StrictlyLower>() =
      M.transpose().template triangularView<Eigen::StrictlyLower>();
    emit("M", {q}, {"q"}, {to_casadi(M)}, {"M"});

    emit(
      "nle", {q, v}, {"q", "v"}, {to_casadi(VectorSX(pinocchio::nonLinearEffects(model, data, q_e, v_e)))},
      {"nle"});
    emit(
      "g", {q}, {"q"}, {to_casadi(VectorSX(pinocchio::computeGeneralizedGravity(model, data, q_e)))},
      {"g"});
    emit(
      "C", {q, v}, {"q", "v"},
      {to_casadi(MatrixSX(pinocchio::computeCoriolisMatrix(model, data, q_e, v_e)))}, {"C"});
    emit(
      "rnea", {q, v, a}, {"q", "v", "a"},
      {to_casadi(VectorSX(pinocchio::rnea(model, data, q_e, v_e, a_e)))}, {"tau"});
    // ABA in local frames: a link's articulated inertia about its own joint stays a function of
    // the parameters alone where it can (the last link's: m2 a2^2), which the closed loop's
    // emitter then computes once per design; in world frames every one depends on q. 1678 ->
    // 1550 instructions and 16 -> 12 divisions per closed-loop RK4 step.
    emit(
      "aba", {q, v, tau}, {"q", "v", "tau"},
      {to_casadi(VectorSX(pinocchio::aba(model, data, q_e, v_e, tau_e, pinocchio::Convention::LOCAL)))},
      {"a"});

    const SX T = pinocchio::computeKineticEnergy(model, data, q_e, v_e);
    emit("kinetic_energy", {q, v}, {"q", "v"}, {T}, {"T"});
    const SX V = pinocchio::computePotentialEnergy(model, data, q_e);
    emit("potential_energy", {q}, {"q"}, {V}, {"V"});

    // Tip Jacobian in LOCAL_WORLD_ALIGNED: linear rows are world-frame velocities of the tip.
    pinocchio::computeJointJacobians(model, data, q_e);
    pinocchio::updateFramePlacements(model, data);
    MatrixSX J6 = MatrixSX::Zero(6, nv);
    for (Eigen::Index i = 0; i < J6.size(); ++i)
      J6.data()[i] = SX(0);
    pinocchio::getFrameJacobian(model, data, tip_id, pinocchio::LOCAL_WORLD_ALIGNED, J6);
    emit("J6", {q}, {"q"}, {to_casadi(J6)}, {"J6"});

    pinocchio::computeJointJacobiansTimeVariation(model, data, q_e, v_e);
    MatrixSX dJ6(6, nv);
    for (Eigen::Index i = 0; i < dJ6.size(); ++i)
      dJ6.data()[i] = SX(0);
    pinocchio::getFrameJacobianTimeVariation(
      model, data, tip_id, pinocchio::LOCAL_WORLD_ALIGNED, dJ6);
    emit("Jdot6", {q, v}, {"q", "v"}, {to_casadi(dJ6)}, {"Jdot6"});

    // Jdot v without Jdot: the tip's classical acceleration (linear; angular) at zero joint
    // acceleration, one forward pass of velocities and bias accelerations, so the closed loop
    // does not form the 6 x nv matrix only to multiply it by v.
    VectorSX a0(nv);
    for (Eigen::Index i = 0; i < nv; ++i)
      a0[i] = SX(0);
    pinocchio::forwardKinematics(model, data, q_e, v_e, a0);
    const auto bias =
      pinocchio::getFrameClassicalAcceleration(model, data, tip_id, pinocchio::LOCAL_WORLD_ALIGNED);
    VectorSX Jdotv6(6);
    Jdotv6 << bias.linear(), bias.angular();
    emit("Jdotv6", {q, v}, {"q", "v"}, {to_casadi(Jdotv6)}, {"Jdotv6"});

    pinocchio::framesForwardKinematics(model, data, q_e);
    const SE3 & oMf = data.oMf[tip_id];
    emit("tip_placement", {q}, {"q"}, {to_casadi(MatrixSX(oMf.toHomogeneousMatrix()))},
         {"tip_placement"});
    return out;
  }
} // namespace oscarm

NB_MODULE(_bridge, m)
{
  m.doc() = "Pinocchio's algorithms on casadi::SX, returned as serialized casadi Functions.";
  m.attr("FIELDS_PER_JOINT") = oscarm::kFieldsPerJoint;
  m.attr("PLACEMENT_FIELDS") = oscarm::kPlacementFields;
  m.attr("INERTIA_FIELDS") = oscarm::kInertiaFields;
  m.attr("BRIDGE_VERSION") = OSCARM_BRIDGE_VERSION;
  m.attr("SOURCE_DIR") = OSCARM_SOURCE_DIR;
  m.def(
    "derive", &oscarm::derive, nb::arg("joint_types"), nb::arg("joint_axes"), nb::arg("parents"),
    nb::arg("joint_names"), nb::arg("tip_parent_joint"), nb::arg("tip_frame_name"),
    nb::arg("fields"),
    "Derive M, nle, g, C, rnea, aba, energies, the tip's 6xnv Jacobian, its time variation and "
    "placement. Returns {name: serialized casadi Function}.");
}
