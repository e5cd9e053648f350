"""The baked closed loop: parameters compiled in, for models whose parameters enter
non-affinely (a rod's inertia m l^2/12), picked automatically by simulate, sweep and tune."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import run_cli

from oscarm import OscarmError
from oscarm.experiment import Experiment, Gains
from oscarm.simulation import Simulator
from oscarm.tuning.search import robustness

SKEWED = str(Path(__file__).parent / "fixtures" / "skewed_arm.toml")
GAINS = Gains.of(np.array([20.0, 40.0]), np.array([8.0, 12.0]), 0.5)


@pytest.mark.parametrize("experiment", [Experiment(horizon=0.5), Experiment(horizon=0.5, model_error={"m2": 1.2, "Kb": 0.9}),
                                        Experiment(horizon=0.5, mode="continuous", disturbance="impulse")])
def test_baked_equals_parametric_on_an_affine_model(experiment):
    """The same closed loop with the parameters compiled in or passed at run time (ACCTC: the
    controller's model compiled from the scaled parameters)."""
    baked = Simulator(experiment, variant="baked")
    parametric = Simulator(experiment, variant="parametric")
    assert (baked.variant, parametric.variant) == ("baked", "parametric")
    a, b = baked.run(GAINS), parametric.run(GAINS)
    for name in ("H", "q", "tau"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-10)
    assert a.provenance["variant"] == "baked" and a.provenance["parameters"] == b.provenance["parameters"]


def test_auto_picks_baked_where_parameters_enter_non_affinely(capsys):
    assert Simulator(Experiment(horizon=0.2), SKEWED).variant == "baked"
    assert Simulator(Experiment(horizon=0.2)).variant == "parametric"
    code, out, err = run_cli(["simulate", "--params", SKEWED, "--json", "--mode", "continuous"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert data["variant"] == "baked" and not data["diverged"]
    # Exact CCTC: the skewed arm tracks like the 2R (Eq. 21), baked or not.
    code, out, _ = run_cli(["simulate", "--json", "--mode", "continuous"], capsys)
    assert data["x"]["rms"] == pytest.approx(json.loads(out)["x"]["rms"], rel=1e-6)
    for verb in (["sweep", "--axis", "z"], ["tune", "--axis", "x"]):
        code, out, err = run_cli([*verb, "--params", SKEWED, "--json"], capsys)
        assert code == 0, err
        data = json.loads(out)
        assert data.get("variant", data.get("provenance", {}).get("variant")) == "baked"


def test_what_a_baked_kernel_refuses(tmp_path):
    from oscarm.tuning.study import montecarlo

    baked = Simulator(Experiment(horizon=0.2), variant="baked")
    with pytest.raises(OscarmError, match="montecarlo .* needs a parametric kernel"):
        montecarlo(10, 0.1, 0, simulator=baked, out=tmp_path / "mc")
    assert not (tmp_path / "mc").exists()
    with pytest.raises(OscarmError, match="p_plant and p_ctrl are refused"):
        baked.loop.run(GAINS, baked.experiment, p_plant=np.ones(9))
    with pytest.raises(OscarmError, match=r"compiles in the model error none; the experiment asks for \{'m2': 1.2\}"):
        baked.loop.run(GAINS, Experiment(horizon=0.2, model_error={"m2": 1.2}))
    with pytest.raises(OscarmError, match="robustness .* needs a parametric kernel; this one is baked: variant = "
                                          "'baked' was asked for"):
        robustness({"x": {"Kp": 40, "Kd": 10, "Ki": 0}, "y": {"Kp": 40, "Kd": 10, "Ki": 0}}, simulator=baked)


def test_a_baked_kernel_says_which_fields_made_it_baked(tmp_path, capsys):
    """A baked kernel of a model not affine in its parameters names the fields that are not,
    as derive_field_map finds them, in one line, from the API and the CLI, however the kernel
    was asked for ("baked" or "auto": one folder)."""
    from test_bad_input import assert_one_line_error

    from oscarm.symbolic.derive import derive_field_map
    from oscarm.tuning.study import montecarlo
    from oscarm.urdf import load_description

    with pytest.raises(OscarmError) as derived:
        derive_field_map(load_description(SKEWED))
    fields = str(derived.value).split(" are not affine")[0].split("model field(s) ")[1]
    # Asked for by name first (a structure no other test builds: this builds the folder), then
    # "auto", which shares it: both say the model's reason.
    experiment = Experiment(horizon=0.2, mode="continuous", disturbance="sine")
    skewed = Simulator(experiment, SKEWED, variant="baked")
    assert skewed.loop.manifest["build"] and skewed.loop.folder == Simulator(experiment, SKEWED).loop.folder
    with pytest.raises(OscarmError, match="this one is baked: .*model field") as info:
        montecarlo(4, 0.1, 0, simulator=skewed, out=tmp_path / "mc")
    assert fields in str(info.value) and "\n" not in str(info.value)
    assert_one_line_error(*run_cli(["montecarlo", "--params", SKEWED, "--samples", "4", "--spread", "0.1", "--out",
                                    str(tmp_path / "cli")], capsys),
                          "needs a parametric kernel; this one is baked", fields)
    assert not (tmp_path / "mc").exists() and not (tmp_path / "cli").exists()
