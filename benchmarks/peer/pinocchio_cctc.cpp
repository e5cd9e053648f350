// The C++ Pinocchio peer of benchmarks/bench_real_arms.py.
//
// It runs the closed loop oscarm's kernel runs in continuous mode -- exact CCTC (Eq. 19,
// J+ = J^T (J J^T)^-1, the spring and damper cancelled) in every stage of a fixed-step RK4, the
// plant by forward dynamics -- on numeric Pinocchio, as a C++ user of Pinocchio would write it:
// J and J-dot v from one forward-kinematics pass (the frame's classical acceleration at zero
// joint acceleration), the torque by RNEA, the plant by ABA. A model with mimic joints is built
// with every joint its own coordinate and reduced by q_all = S q + c (Pinocchio's ABA does not
// take mimic joints): M = S^T M_all S, nle = S^T nle_all, J = J_all S, and the plant solves
// M qdd = tau - nle by Cholesky.
//
// Usage: pinocchio_cctc INPUT TRAJECTORY_OUT. INPUT is whitespace-separated (written by the
// benchmark): the URDF path and tip frame; gravity (3); nq_all nq m; the task rows (m); S
// (nq_all x nq, row-major) and c (nq_all); K and D (nq x nq, row-major); q0 (nq); Hd (m); dt and
// the number of steps; the number of designs and per design Kp, Kd, Ki (m each); threads;
// repeats. It prints one JSON line of timings and writes design 0's q at every sample (steps + 1
// rows of nq doubles) to TRAJECTORY_OUT.

#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/parsers/urdf.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <limits>
#include <string>
#include <thread>
#include <vector>

namespace pin = pinocchio;
using Eigen::MatrixXd;
using Eigen::VectorXd;

namespace {

struct Problem {
  pin::Model model;
  pin::FrameIndex frame = 0;
  int nq = 0, m = 0;
  std::vector<int> rows;
  MatrixXd S, K, D;
  VectorXd c, q0, Hd;
  bool reduced = false;  // S != identity (mimic joints)
  double dt = 0;
  long steps = 0;
  std::vector<VectorXd> Kp, Kd, Ki;
  int threads = 1, repeats = 1;
};

MatrixXd read_matrix(std::istream& in, int r, int c) {
  MatrixXd out(r, c);
  for (int i = 0; i < r; ++i)
    for (int j = 0; j < c; ++j) in >> out(i, j);
  return out;
}

VectorXd read_vector(std::istream& in, int n) {
  VectorXd out(n);
  for (int i = 0; i < n; ++i) in >> out(i);
  return out;
}

Problem read_problem(const char* path) {
  std::ifstream in(path);
  if (!in) throw std::runtime_error(std::string("cannot read ") + path);
  Problem p;
  std::string urdf, tip;
  in >> urdf >> tip;
  pin::urdf::buildModel(urdf, p.model);
  Eigen::Vector3d g;
  in >> g(0) >> g(1) >> g(2);
  p.model.gravity.linear(g);
  int nq_all;
  in >> nq_all >> p.nq >> p.m;
  if (nq_all != p.model.nq || p.model.nq != p.model.nv) throw std::runtime_error("coordinate count mismatch");
  p.rows.resize(p.m);
  for (int& r : p.rows) in >> r;
  p.S = read_matrix(in, nq_all, p.nq);
  p.c = read_vector(in, nq_all);
  p.reduced = nq_all != p.nq || !p.S.isIdentity(0.0) || p.c.any();
  p.K = read_matrix(in, p.nq, p.nq);
  p.D = read_matrix(in, p.nq, p.nq);
  p.q0 = read_vector(in, p.nq);
  p.Hd = read_vector(in, p.m);
  in >> p.dt >> p.steps;
  long designs;
  in >> designs;
  for (long i = 0; i < designs; ++i) {
    p.Kp.push_back(read_vector(in, p.m));
    p.Kd.push_back(read_vector(in, p.m));
    p.Ki.push_back(read_vector(in, p.m));
  }
  in >> p.threads >> p.repeats;
  if (!in) throw std::runtime_error("truncated input");
  p.frame = p.model.getFrameId(tip, pin::BODY);  // the link's frame, as oscarm's tip frame
  if (p.frame >= p.model.frames.size()) throw std::runtime_error("no frame " + tip);
  return p;
}

// One closed loop: its own Data and work buffers (allocated once, so that the hot loop does not
// allocate), so that threads share nothing but the read-only problem.
class Loop {
 public:
  explicit Loop(const Problem& p)
      : p_(p), data_(p.model), J6_(MatrixXd::Zero(6, p.model.nv)), dJ6_(MatrixXd::Zero(6, p.model.nv)), zero_(VectorXd::Zero(p.model.nv)),
        qa_(p.model.nq), va_(p.model.nv), qdd_all_(p.model.nv), J_(p.m, p.nq), JJt_(p.m, p.m), H_(p.m), Jdot_v_(p.m),
        e_(p.m), a_(p.m), y_(p.m), qdd_cmd_(p.nq), tau_(p.nq), force_(p.nq), M_(p.nq, p.nq), nle_(p.nq),
        llt_task_(p.m), llt_joint_(p.nq), zt_(2 * p.nq + p.m), k1_(zt_.size()), k2_(zt_.size()), k3_(zt_.size()),
        k4_(zt_.size()) {}

  // d/dt [q, v, eps] at (q, v, eps) for design i.
  void rhs(const VectorXd& z, long i, VectorXd& dz) {
    const int nq = p_.nq, m = p_.m;
    const auto q = z.segment(0, nq), v = z.segment(nq, nq), eps = z.segment(2 * nq, m);
    if (p_.reduced) {
      qa_.noalias() = p_.S * q;
      qa_ += p_.c;
      va_.noalias() = p_.S * v;
    } else {
      qa_ = q;
      va_ = v;
    }
    pin::forwardKinematics(p_.model, data_, qa_, va_, zero_);
    pin::computeJointJacobians(p_.model, data_);
    const auto& oMf = pin::updateFramePlacement(p_.model, data_, p_.frame);
    J6_.setZero();
    pin::getFrameJacobian(p_.model, data_, p_.frame, pin::LOCAL_WORLD_ALIGNED, J6_);
    const Eigen::Vector3d Jdv = pin::getFrameClassicalAcceleration(p_.model, data_, p_.frame,
                                                                   pin::LOCAL_WORLD_ALIGNED).linear();
    for (int r = 0; r < m; ++r) {
      if (p_.reduced)
        J_.row(r).noalias() = J6_.row(p_.rows[r]) * p_.S;
      else
        J_.row(r) = J6_.row(p_.rows[r]);
      H_(r) = oMf.translation()(p_.rows[r]);
      Jdot_v_(r) = Jdv(p_.rows[r]);
    }
    e_ = p_.Hd - H_;
    a_.noalias() = J_ * v;
    a_ = p_.Kd[i].cwiseProduct(-a_) + p_.Kp[i].cwiseProduct(e_) + p_.Ki[i].cwiseProduct(eps) - Jdot_v_;
    JJt_.noalias() = J_ * J_.transpose();
    llt_task_.compute(JJt_);
    y_ = llt_task_.solve(a_);
    qdd_cmd_.noalias() = J_.transpose() * y_;
    if (p_.reduced) {
      qdd_all_.noalias() = p_.S * qdd_cmd_;
      tau_.noalias() = p_.S.transpose() * pin::rnea(p_.model, data_, qa_, va_, qdd_all_);
    } else {
      tau_ = pin::rnea(p_.model, data_, qa_, va_, qdd_cmd_);
    }
    // The controller cancels the spring and damper; the plant, a separate computation, feels
    // the controller's torque and its own spring and damper (as in oscarm's kernel).
    tau_.noalias() += p_.K * q;
    tau_.noalias() += p_.D * v;
    force_ = tau_;
    force_.noalias() -= p_.K * q;
    force_.noalias() -= p_.D * v;
    dz.segment(0, nq) = v;
    if (p_.reduced) {
      pin::crba(p_.model, data_, qa_);
      data_.M.triangularView<Eigen::StrictlyLower>() = data_.M.transpose().triangularView<Eigen::StrictlyLower>();
      M_.noalias() = p_.S.transpose() * data_.M * p_.S;
      nle_.noalias() = p_.S.transpose() * pin::nonLinearEffects(p_.model, data_, qa_, va_);
      force_ -= nle_;
      llt_joint_.compute(M_);
      dz.segment(nq, nq) = llt_joint_.solve(force_);
    } else {
      dz.segment(nq, nq) = pin::aba(p_.model, data_, qa_, va_, force_);
    }
    dz.segment(2 * nq, m) = e_;
  }

  // The whole trajectory of design i; q at every sample into `trajectory` when given.
  VectorXd run(long i, std::vector<double>* trajectory) {
    const int nq = p_.nq;
    VectorXd z = VectorXd::Zero(zt_.size());
    z.segment(0, nq) = p_.q0;
    const double dt = p_.dt;
    for (long k = 0; k <= p_.steps; ++k) {
      if (trajectory) trajectory->insert(trajectory->end(), z.data(), z.data() + nq);
      if (k == p_.steps) break;
      rhs(z, i, k1_);
      zt_ = z + dt / 2 * k1_;
      rhs(zt_, i, k2_);
      zt_ = z + dt / 2 * k2_;
      rhs(zt_, i, k3_);
      zt_ = z + dt * k3_;
      rhs(zt_, i, k4_);
      z += dt / 6 * (k1_ + 2 * k2_ + 2 * k3_ + k4_);
    }
    return z;
  }

  // The same terms as oscarm's `terms` (M, nle, g, C, J, J-dot), as bench_dynamics times them;
  // for a mimic model those of the model with every joint its own coordinate, at q_all, v_all.
  void terms(const VectorXd& q, const VectorXd& v) {
    if (p_.reduced) {
      qa_.noalias() = p_.S * q;
      qa_ += p_.c;
      va_.noalias() = p_.S * v;
    } else {
      qa_ = q;
      va_ = v;
    }
    pin::crba(p_.model, data_, qa_);
    pin::nonLinearEffects(p_.model, data_, qa_, va_);
    pin::computeGeneralizedGravity(p_.model, data_, qa_);
    pin::computeCoriolisMatrix(p_.model, data_, qa_, va_);
    // Fills the joint Jacobians and their time variation in one pass (and the placements).
    pin::computeJointJacobiansTimeVariation(p_.model, data_, qa_, va_);
    pin::updateFramePlacement(p_.model, data_, p_.frame);
    J6_.setZero();
    pin::getFrameJacobian(p_.model, data_, p_.frame, pin::LOCAL_WORLD_ALIGNED, J6_);
    dJ6_.setZero();
    pin::getFrameJacobianTimeVariation(p_.model, data_, p_.frame, pin::LOCAL_WORLD_ALIGNED, dJ6_);
  }

 private:
  const Problem& p_;
  pin::Data data_;
  MatrixXd J6_, dJ6_;
  VectorXd zero_, qa_, va_, qdd_all_;
  MatrixXd J_, JJt_;
  VectorXd H_, Jdot_v_, e_, a_, y_, qdd_cmd_, tau_, force_;
  MatrixXd M_;
  VectorXd nle_;
  Eigen::LLT<MatrixXd> llt_task_, llt_joint_;
  VectorXd zt_, k1_, k2_, k3_, k4_;
};

double seconds_since(std::chrono::steady_clock::time_point start) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: %s INPUT TRAJECTORY_OUT\n", argv[0]);
    return 2;
  }
  try {
    const Problem p = read_problem(argv[1]);
    const int threads = p.threads, repeats = p.repeats;
    Loop loop(p);
    const long designs = static_cast<long>(p.Kp.size());

    std::vector<double> trajectory;
    loop.run(0, &trajectory);
    std::ofstream(argv[2], std::ios::binary)
        .write(reinterpret_cast<const char*>(trajectory.data()), static_cast<std::streamsize>(trajectory.size() * 8));

    double one = std::numeric_limits<double>::infinity();
    for (int r = 0; r < repeats; ++r) {
      const auto start = std::chrono::steady_clock::now();
      loop.run(0, nullptr);
      one = std::min(one, seconds_since(start));
    }

    const VectorXd v = VectorXd::LinSpaced(p.nq, 0.1, -0.4);
    const long calls = 20000;
    double terms = std::numeric_limits<double>::infinity();
    for (int r = 0; r < 5; ++r) {
      const auto start = std::chrono::steady_clock::now();
      for (long k = 0; k < calls; ++k) loop.terms(p.q0, v);
      terms = std::min(terms, seconds_since(start) / calls);
    }

    double batch = std::numeric_limits<double>::infinity();
    for (int r = 0; r < repeats; ++r) {
      const auto start = std::chrono::steady_clock::now();
      std::vector<std::thread> pool;
      for (int t = 0; t < threads; ++t) {
        pool.emplace_back([&, t] {
          Loop mine(p);
          for (long i = t; i < designs; i += threads) mine.run(i, nullptr);
        });
      }
      for (auto& worker : pool) worker.join();
      batch = std::min(batch, seconds_since(start));
    }
    std::printf("{\"one_trajectory_s\": %.9g, \"batch_s\": %.9g, \"terms_s\": %.9g, \"designs\": %ld, \"steps\": %ld, "
                "\"threads\": %d, \"reduced\": %s}\n",
                one, batch, terms, designs, p.steps, threads, p.reduced ? "true" : "false");
  } catch (const std::exception& exc) {
    std::fprintf(stderr, "pinocchio_cctc: %s\n", exc.what());
    return 1;
  }
  return 0;
}
