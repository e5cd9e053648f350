"""`oscarm reproduce --quick`: the report's numbers equal direct API calls; every figure exists."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oscarm.cli import main
from oscarm.experiment import Experiment
from oscarm.ship_deck import BASE_DAMPING
from oscarm.ship_deck import FIGURES as SHIP_DECK_FIGURES
from oscarm.simulation import Simulator
from oscarm.tuning.gm11 import predict_families
from oscarm.tuning.sweeps import sweep

FIGURES = ["fig5_tracking_error_x.png", "fig6_tracking_error_y.png", "fig8a_modification_x.png",
           "fig8b_modification_y.png", "fig8c_tip_path.png", "fig12c_acctc_tip_path.png", "fig9a_zn_vs_grey_x.png",
           "fig9b_zn_vs_grey_y.png",
           "fig12a_acctc_x.png", "fig12b_acctc_y.png", "fig10c_base_vibration.png"]
#: The paper's experiments on the emulated rig (oscarm.rig).
RIG_FIGURES = ["fig10a_rig_x.png", "fig10b_rig_y.png", "fig10c_rig_base.png", "fig11a_rig_x.png", "fig11b_rig_y.png",
               "fig11c_rig_base.png", "fig13a_rig_acctc_x.png", "fig13b_rig_acctc_y.png"]
FIGURES += RIG_FIGURES
#: Fig. 7, drawn as a flowchart (no axes).
FLOWCHART = "fig7_flowchart.png"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The quick report with the extended section (a Panda on a ship's deck, the case without base
    damping: its kernel takes about 90 s to build, shared with tests/test_ship_deck.py)."""
    out = tmp_path_factory.mktemp("report")
    assert main(["reproduce", "--quick", "--extended", "--quiet", "--out", str(out)]) == 0
    return out


def test_the_extended_section_follows_the_papers_part(report):
    text = (report / "report.md").read_text()
    assert "## Beyond the paper: a Panda on a ship's deck" in text
    assert text.index("Beyond the paper") > text.index("## Fig. 10(c)")  # after the paper's part
    summary = json.loads((report / "results.json").read_text())["ship_deck"]["summary"]
    assert list(summary) == list(BASE_DAMPING)[:1] and not any(case["diverged"] for case in summary.values())
    for case in summary.values():  # the tool holds its pose to a hundredth of the deck's heave
        assert case["max_position_error"] < 0.01 * case["base_rms"]["heave"] and case["max_orientation_error"] < 1e-3


def test_report_tables_equal_direct_api_calls(report):
    results = json.loads((report / "results.json").read_text())
    sim = Simulator(Experiment(horizon=1.0))
    for axis in ("x", "y"):
        table = sweep(axis, simulator=sim)
        direct = table.as_dict()
        assert results["prediction"][axis] == predict_families(table)  # GM(1,1) of each family, in the report too
        assert results["tables"][axis]["Gamma"] == direct["Gamma"]
        assert results["tables"][axis]["families"] == direct["families"]
    md = (report / "report.md").read_text()
    gamma = results["tables"]["x"]["Gamma"]["Kd"]
    assert f"{gamma:.5f}" in md


def test_the_passive_base_acctc_rows_equal_direct_calls(report):
    """The report's ACCTC on a passive base: the summaries of direct simulate calls with the same
    experiment (passive_base = true) and the tuned gains the report recorded."""
    from dataclasses import replace

    from oscarm.experiment import Gains
    from oscarm.simulation import simulate

    results = json.loads((report / "results.json").read_text())
    final = results["modification"]["final"]
    gains = Gains.of(*([final[a][g] for a in ("x", "y")] for g in ("Kp", "Kd", "Ki")))
    base = Experiment(horizon=1.0, passive_base=True)
    for name, experiment in (("CCTC (exact model)", base),
                             ("ACCTC, the paper's printed model", replace(base, estimate="paper-printed"))):
        direct = simulate(experiment, gains, allow_unstable=True).summary()
        assert results["acctc_passive_base"][name]["x"] == direct["x"], name
        assert results["acctc_passive_base"][name]["base_rms"] == direct["base_rms"], name
    assert "### The same on a passive base" in (report / "report.md").read_text()


def test_every_figure_is_a_png(report):
    for name in [*FIGURES, FLOWCHART]:
        assert (report / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"({name})" in (report / "report.md").read_text()


def test_the_flowchart_draws_the_process_the_run_used(report):
    """Fig. 7's boxes come from the process definition modification_process takes its defaults
    from (FIG7): the axes in its order, each axis's gains in the grey order its sweep found."""
    import inspect

    from oscarm.tuning.modification import FIG7, modification_process

    defaults = {k: v.default for k, v in inspect.signature(modification_process).parameters.items()}
    assert (defaults["start"], defaults["axes"], defaults["gain_range"]) == (FIG7.start, FIG7.axes, FIG7.gain_range)
    results = json.loads((report / "results.json").read_text())
    order = results["modification"]["order"]
    boxes = results["flowchart"]
    tuned = [b for b in boxes if ": tune " in b]
    assert tuned == [b for b in tuned if b.startswith("axis ")] and len(tuned) == sum(len(o) for o in order.values())
    expected = [f"axis {axis}, rank {k + 1}: tune {gain}" for axis in FIG7.axes for k, gain in enumerate(order[axis])]
    assert [b.split(",", 2)[0] + "," + b.split(",", 2)[1] for b in tuned] == expected
    assert boxes[0].startswith("start: (Kp, Kd, Ki) = (50, 60, 70)")


def test_figures_have_the_expected_axes(report):
    axes = json.loads((report / "results.json").read_text())["figures"]
    assert set(axes) == set(FIGURES)
    for name in ("fig5_tracking_error_x.png", "fig6_tracking_error_y.png"):
        assert axes[name]["ylabel"].startswith("RMS tracking error x_j") and "gain value" in axes[name]["xlabel"]
    for name in ("fig8a_modification_x.png", "fig9a_zn_vs_grey_x.png", "fig12a_acctc_x.png"):
        assert axes[name] == {"xlabel": "time [s]", "ylabel": "tip x [m]"}
    for name in ("fig8b_modification_y.png", "fig9b_zn_vs_grey_y.png", "fig12b_acctc_y.png"):
        assert axes[name] == {"xlabel": "time [s]", "ylabel": "tip y [m]"}
    for name in ("fig8c_tip_path.png", "fig12c_acctc_tip_path.png"):
        assert axes[name] == {"xlabel": "tip x [m]", "ylabel": "tip y [m]"}
    assert axes["fig10c_base_vibration.png"] == {"xlabel": "time [s]", "ylabel": "base from equilibrium [mm]"}
    for name in RIG_FIGURES:
        what = "base from equilibrium [mm]" if "base" in name else f"tip {'y' if '_y' in name else 'x'} [m]"
        assert axes[name] == {"xlabel": "time [s]", "ylabel": what}, name


def test_the_rig_section_is_labelled_simulated_and_equals_a_direct_run(report):
    """Figs. 10, 11, 13 on the emulated rig: every assumption printed with its reason, every
    caption says simulated, and the numbers are those of oscarm.rig.run_rig (seeded)."""
    from oscarm.rig import load_rig, run_rig

    results = json.loads((report / "results.json").read_text())
    md = (report / "report.md").read_text()
    section = md[md.index("## The paper's experiments, simulated on an emulated rig"):]
    rig = load_rig()
    for name, reason in rig.assumptions.items():
        assert results["rig"]["assumptions"][name]["reason"] == reason and reason in section
    for name in RIG_FIGURES:
        caption = section[section.index(f"({name})"):].split("\n", 3)[2]
        assert "emulated rig" in caption and caption.endswith("simulated.*"), name
    direct = run_rig(quick=True)["summary"]
    assert json.loads(json.dumps(direct, default=str)) == results["rig"]["summary"]


def _html_references(html: str) -> tuple[list[dict], list[str], int]:
    """The page's images (their attributes), every src/href it holds, and its tables."""
    from html.parser import HTMLParser

    images, references, tables = [], [], []

    class Page(HTMLParser):
        def handle_starttag(self, tag, attrs):
            attrs = dict(attrs)
            if tag == "img":
                images.append(attrs)
            if tag == "table":
                tables.append(tag)
            references.extend(value for key, value in attrs.items() if key in ("src", "href") and value)

    Page().feed(html)
    return images, references, len(tables)


def test_the_html_report_is_self_contained_with_every_table_and_figure(report):
    """Every figure is embedded as a PNG data URI, the same bytes as the file beside the page;
    nothing is referenced outside the page; every table of report.md is there."""
    import base64

    html = (report / "report.html").read_text()
    images, references, tables = _html_references(html)
    assert tables == (report / "report.md").read_text().count("\n|---") and tables >= 6
    assert sorted(img["title"] for img in images) == sorted([*FIGURES, FLOWCHART, *SHIP_DECK_FIGURES])
    for img in images:
        prefix = "data:image/png;base64,"
        assert img["src"].startswith(prefix)
        data = base64.b64decode(img["src"][len(prefix):], validate=True)
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and data == (report / img["title"]).read_bytes()
    assert all(ref.startswith("data:") for ref in references)


def test_the_html_report_renders_in_headless_chromium(report, tmp_path):
    """A screenshot of the page in a real browser (skipped where no Chromium is installed; see the
    README's Reproduce section): it loads alone and draws the figures (a page of tall height)."""
    import shutil
    import subprocess

    browser = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
    if browser is None:
        pytest.skip("no chromium on PATH")
    shot = tmp_path / "page.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                    "--window-size=1200,4000", (report / "report.html").as_uri()], check=True, capture_output=True,
                   timeout=60)
    data = shot.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 50_000  # a blank page is a few kB


def test_provenance_is_recorded(report):
    p = json.loads((report / "results.json").read_text())["provenance"]
    for key in ("oscarm", "casadi", "pinocchio", "kernel_hash", "parameters", "seconds"):
        assert key in p


def test_monte_carlo_rows_equal_direct_robustness_calls(report):
    """The report's ACCTC Monte Carlo: the numbers of `robustness` with the same seed, and the
    same draws in every row (the count of samples that stay in is what differs)."""
    from dataclasses import replace

    from oscarm.tuning.search import robustness

    results = json.loads((report / "results.json").read_text())
    rows = results["monte_carlo"]
    assert len(rows) == 4
    default = {axis: {"Kp": 40.0, "Kd": 10.0, "Ki": 0.0} for axis in ("x", "y")}
    for kn in (0.0, 20.0):
        simulator = Simulator(replace(Experiment(horizon=1.0), null_space_gain=kn))
        direct = robustness(default, simulator=simulator, spread=0.1, samples=50, seed=0)
        assert rows[f"default gains (40, 10, 0), K_n = {kn:g}"] == json.loads(json.dumps(direct.as_dict()))
    md = (report / "report.md").read_text()
    assert "## ACCTC Monte Carlo" in md and f"{rows['grey-tuned gains, K_n = 20']['diverged']} of 50" in md


def test_the_stability_section_counts_what_jury_refuses_among_the_designs_run(report):
    """Every design the tables and the processes ran, tested again here; the report's counts and
    lists are theirs (none is unstable at the paper's gains and 1 ms)."""
    from oscarm.experiment import Gains
    from oscarm.stability import loop_stability

    results = json.loads((report / "results.json").read_text())
    designs = [s["gains"] for process in ("modification", "modification_multi_response")
               for s in results[process]["steps"]]
    mine = loop_stability(Experiment(), Gains.of(*(np.array([[g[k]] for g in designs]) for k in ("Kp", "Kd", "Ki"))), 2)
    record = results["stability"]["Fig. 7 processes"]
    assert record["unstable"] == int((~mine.designs_stable).sum()) == len(record["unstable_designs"])
    assert record["largest_radius"] == pytest.approx(mine.radius.max(), rel=1e-12)
    assert "### Stability of the sampled loop" in (report / "report.md").read_text()


def test_the_ranking_is_shown_in_m_in_mm_and_in_the_deng_form_beside_the_papers(report):
    """Candour about Eq. 26: Delta carries x_j's unit. The report's three gradings equal direct
    calls on its own x_j; with x_j in metres the run ranks as the paper prints (Kd > Kp > Ki), in
    millimetres and in Deng's form the order flips to Ki > Kp > Kd; the printed Gamma are beside."""
    from oscarm.tuning.grey import grey_relational_grades
    from oscarm.tuning.sweeps import PAPER_GAMMA

    results = json.loads((report / "results.json").read_text())
    md = (report / "report.md").read_text()
    assert "## How far the ranking holds" in md and "least-squares fit" in md
    for axis in ("x", "y"):
        x_j = {f: [d["x_j"] for d in ds] for f, ds in results["tables"][axis]["families"].items()}
        scales = results["grey_scales"][axis]
        direct = {"m": grey_relational_grades(x_j), "deng": grey_relational_grades(x_j, form="deng"),
                  "mm": grey_relational_grades({f: [x * 1e3 for x in v] for f, v in x_j.items()})}
        for name, table in direct.items():
            assert scales[name]["Gamma"] == pytest.approx(dict(table.Gamma), abs=1e-15)
            assert scales[name]["rank"] == dict(table.rank)
        order = {name: sorted(s["rank"], key=s["rank"].get) for name, s in scales.items()}
        assert order == {"m": ["Kd", "Kp", "Ki"], "mm": ["Ki", "Kp", "Kd"], "deng": ["Ki", "Kp", "Kd"]}
        for family, gamma in PAPER_GAMMA[axis].items():
            assert f"{gamma:.5f} (" in md
    for figure in ("fig10c_base_vibration.png", "fig12c_acctc_tip_path.png", "fig13b_rig_acctc_y.png"):
        after = md[md.index(f"({figure})"):]
        assert after.split("## ", 1)[0].count("Caveat: exact CCTC (Eq. 19)") == 1, figure  # in its own section
