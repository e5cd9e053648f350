"""Writing simulation results: CSV with units, a PNG figure, JSON metrics, all or nothing.

Files are written into a temporary folder beside the destination and moved into place only
when every one of them is complete, so a failure never leaves partial output.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from oscarm.coordinates import PAPER_ORDER, axis_unit
from oscarm.errors import FileProblem, InvalidValue, file_problem
from oscarm.runtime.simulation import SimulationResult


def coordinate_units(joint_types) -> list[tuple[str, str, str]]:
    """(position unit, velocity unit, effort unit) per joint from its bridge type."""
    out = []
    for kind in joint_types:
        prismatic = kind.startswith("P")
        out.append(("m", "m/s", "N") if prismatic else ("rad", "rad/s", "N m"))
    return out


def trajectory_table(result: SimulationResult, joint_types, design: int = 0) -> tuple[list[str], np.ndarray]:
    """Column names (with units) and values of one design's trajectory."""
    units = coordinate_units(joint_types)
    axes = result.task_axes
    columns = ["t [s]"]
    columns += [f"{name}_{a} [{axis_unit(a)}]" for name in ("H", "Hd", "e") for a in axes]
    columns += [f"q_{j} [{u[0]}]" for j, u in zip(result.joint_names, units)]
    columns += [f"v_{j} [{u[1]}]" for j, u in zip(result.joint_names, units)]
    columns += [f"tau_{j} [{u[2]}]" for j, u in zip(result.joint_names, units)]
    base_joints = list(result.provenance.get("base_joints", ["base"]))
    base_units = [units[result.joint_names.index(j)][0] if j in result.joint_names else "m" for j in base_joints]
    columns += ([f"base_from_equilibrium [{base_units[0]}]"] if len(base_joints) == 1 else
                [f"base_{j}_from_equilibrium [{u}]" for j, u in zip(base_joints, base_units)])
    data = np.column_stack([
        result.t, result.H[design], result.Hd[design], result.e[design], result.q[design],
        result.v[design], result.tau[design], result.base[design],
    ])
    return columns, data


def plot_response(result: SimulationResult, path: Path, design: int = 0, title: str = "") -> None:
    """H vs Hd per axis, the error, and the base displacement, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for a, axis in enumerate(result.task_axes):
        line = axes[0].plot(result.t, result.H[design, :, a], label=f"H_{axis}")[0]
        axes[0].plot(result.t, result.Hd[design, :, a], "--", color=line.get_color(), label=f"Hd_{axis}")
        axes[1].plot(result.t, result.e[design, :, a] * 1e3, label=f"e_{axis}")
    units = sorted({axis_unit(a) for a in result.task_axes}, reverse=True)  # m before rad
    axes[0].set_ylabel("tip position [m]" if units == ["m"] else f"tip pose [{' or '.join(units)}]")
    axes[1].set_ylabel(f"error [{' or '.join('m' + u for u in units)}]")
    base = result.base[design].reshape(len(result.t), -1)
    for k, joint in enumerate(result.provenance.get("base_joints", ["base"])[:base.shape[1]]):
        axes[2].plot(result.t, base[:, k] * 1e3, label=joint)
    kinds = {"mrad" if result.provenance.get("base_units", {}).get(j) == "rad" else "mm"
             for j in result.provenance.get("base_joints", ["base"])}
    axes[2].set_ylabel(f"base from equilibrium [{' or '.join(sorted(kinds))}]")
    if base.shape[1] > 1:
        axes[2].legend(fontsize=8)
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(ncol=2, fontsize=8)
    axes[1].legend(fontsize=8)
    if title:
        axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check_output_folder(out_dir: str | Path) -> Path:
    """Refuse, before any work is done, an output folder that could not be written.

    ``out_dir`` must be a folder or not exist yet; its nearest existing ancestor must be a
    writable folder.

    Raises
    ------
    FileProblem
        Naming the path and what is in the way.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FileProblem(f"output folder {out_dir}: a file is in the way")
    ancestor = out_dir if out_dir.exists() else out_dir.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise FileProblem(f"output folder {out_dir}: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise FileProblem(f"output folder {out_dir}: {ancestor} is not writable")
    return out_dir


def _sweep_staging(parent: Path, stem: str) -> None:
    """Remove staging folders of earlier runs into the same output that were killed."""
    for old in parent.glob(f"{stem}*"):
        # Exactly <pid>-<random> after the stem (tempfile's random part has no "-"): the
        # staging of an output named "<name>-<digits>..." is not this output's.
        pid, sep, rest = old.name[len(stem):].partition("-")
        if not (sep and pid.isdigit() and rest and "-" not in rest):
            continue
        pid = int(pid)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(old, ignore_errors=True)
        except PermissionError:  # another user's live process
            pass


def write_outputs(out_dir: str | Path, files: dict[str, callable]) -> list[Path]:
    """Write files all or nothing: ``files`` maps a name to a writer ``f(path)``.

    All writers run, in the order given (a writer may read what the ones before it staged), into
    a staging folder beside ``out_dir`` first; only if all succeed are the
    files moved into ``out_dir`` (created if needed). Files of the same names already there are
    put back if a move fails. Staging folders left by a killed run into the same ``out_dir``
    are removed first.

    Raises
    ------
    FileProblem
        If the folder cannot be written (checked before any writer runs) or a write fails.
    """
    out_dir = check_output_folder(out_dir)
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        stem = f".oscarm-out-{out_dir.name}-"
        _sweep_staging(out_dir.parent, stem)
        tmp = Path(tempfile.mkdtemp(prefix=f"{stem}{os.getpid()}-", dir=out_dir.parent))
    except OSError as exc:
        raise file_problem(exc, f"output folder {out_dir}") from None
    try:
        for name, writer in files.items():
            writer(tmp / name)
        out_dir.mkdir(parents=True, exist_ok=True)
        previous = tmp / ".previous"
        previous.mkdir()
        moved = []
        try:
            for name in files:
                if (out_dir / name).exists():
                    os.replace(out_dir / name, previous / name)
                moved.append(name)
                os.replace(tmp / name, out_dir / name)
        except OSError:
            for name in moved:  # undo: the earlier files back in place
                if (previous / name).exists():
                    os.replace(previous / name, out_dir / name)
                elif (out_dir / name).exists():
                    (out_dir / name).unlink()
            raise
        return [out_dir / name for name in files]
    except OSError as exc:
        raise file_problem(exc, f"writing into {out_dir}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_csv(path: Path, columns: list[str], data: np.ndarray) -> None:
    """A CSV with a header row of column names (units in brackets)."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for row in data:
            writer.writerow([repr(float(x)) for x in row])


def write_json(path: Path, data) -> None:
    """JSON, indented, never NaN (callers convert undefined values to None)."""
    path.write_text(json.dumps(data, indent=2, allow_nan=False))


def is_paper_arm(joint_names, parameter_names) -> bool:
    """Whether a model is the paper's 2R arm on its prismatic base (its joints, lengths a1, a2),
    which :func:`animate` draws by Eq. 30 without a ``chain``."""
    return {"a1", "a2"} <= set(parameter_names) and sorted(joint_names) == sorted(PAPER_ORDER)


def check_animated(joint_names, parameter_names) -> None:
    """Refuse, in one line, a model :func:`animate` cannot draw without its ``chain``."""
    if not is_paper_arm(joint_names, parameter_names):
        raise InvalidValue(f"animate without chain= draws the paper's 2R arm on its prismatic base (joints "
                          f"{', '.join(PAPER_ORDER)}; lengths a1, a2); this model has joints {', '.join(joint_names)}: "
                          "pass chain=description.chain_points(result.q[design, animation_frames(result)])")


def animation_frames(result: SimulationResult, fps: int = 25, seconds: float | None = None) -> np.ndarray:
    """The samples :func:`animate` draws: one every 1/fps s up to ``seconds`` (default the
    whole run); indices into ``result.t``."""
    horizon = result.t[-1] if seconds is None else min(seconds, result.t[-1])
    return np.searchsorted(result.t, np.arange(0.0, horizon + 1e-12, 1.0 / fps))


def animate(result: SimulationResult, path: Path, design: int = 0, fps: int = 25, seconds: float | None = None,
            chain: tuple[np.ndarray, tuple[tuple[int, int], ...]] | None = None) -> None:
    """A GIF of the arm on its oscillating base (through Pillow), one frame every 1/fps s.

    Without ``chain``, the joints are placed by Eq. 30's geometry, so this draws the default
    model (a planar 2R arm with lengths a1, a2 on the base joint x_b); the base is a block on its
    spring, the reference a cross, the tip's path a line. With ``chain`` (any model), the arm is
    drawn from the given points in two views, the world x-z and x-y planes.

    Parameters
    ----------
    result : SimulationResult
        With trajectories.
    path : Path
        The GIF to write.
    design : int, default 0
        Which design of the batch.
    fps : int, default 25
        Frames per second of simulated time.
    seconds : float, optional
        Draw up to this time (default: the whole run).
    chain : (ndarray, tuple of (int, int)), optional
        The points at each frame, shape (frames, n, 3) in m, world frame, for the samples
        :func:`animation_frames` names (``ModelDescription.chain_points`` of those poses), and
        the segments joining them.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = animation_frames(result, fps, seconds)
    if chain is not None:
        _animate_chain(result, path, design, fps, frames, *chain)
        return
    params = result.provenance["parameters"]
    check_animated(result.joint_names, params)
    a1, a2 = params["a1"], params["a2"]
    i1, i2, base = (result.joint_names.index(name) for name in PAPER_ORDER)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    reach = a1 + a2
    ax.set_xlim(-reach * 1.2, reach * 1.2)
    ax.set_ylim(-reach * 1.2, reach * 1.2)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    arm, = ax.plot([], [], "o-", lw=3, color="tab:blue")
    block, = ax.plot([], [], "s", ms=18, color="tab:gray")
    spring, = ax.plot([], [], "-", color="tab:gray")
    target, = ax.plot([], [], "x", ms=10, color="tab:red")
    trace, = ax.plot([], [], "-", lw=1, color="tab:orange")
    label = ax.text(0.02, 0.95, "", transform=ax.transAxes)

    def draw(k):
        q = result.q[design, k]
        xb, t1, t2 = q[base], q[i1], q[i2]
        elbow = np.array([a1 * np.cos(t1), a1 * np.sin(t1) + xb])
        tip = elbow + a2 * np.array([np.cos(t1 + t2), np.sin(t1 + t2)])
        arm.set_data([0.0, elbow[0], tip[0]], [xb, elbow[1], tip[1]])
        block.set_data([0.0], [xb])
        spring.set_data([0.0, 0.0], [-reach * 1.2, xb])
        target.set_data([result.Hd[design, k, 0]], [result.Hd[design, k, 1]])
        upto = result.H[design, : k + 1]
        trace.set_data(upto[:, 0], upto[:, 1])
        label.set_text(f"t = {result.t[k]:.2f} s")
        return arm, block, spring, target, trace, label

    _save_animation(fig, draw, frames, path, fps)


def _animate_chain(result: SimulationResult, path: Path, design: int, fps: int, frames: np.ndarray, points: np.ndarray,
                   edges) -> None:
    """:func:`animate` for any arm: its segments, the tip's path and the reference, in the world
    x-z and x-y planes."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[0] != len(frames) or points.shape[2] != 3:
        raise InvalidValue(f"chain points must have shape ({len(frames)}, n, 3): one set per frame (got {points.shape})")
    edges = np.asarray(edges, dtype=int)
    tips = points[:, -1]
    # The reference where the task has both of a view's position axes (NaN elsewhere: not drawn).
    target = np.full((len(frames), 3), np.nan)
    for k, axis in enumerate(result.task_axes):
        if axis in ("x", "y", "z"):
            target[:, "xyz".index(axis)] = result.Hd[design, frames, k]
    views = (("x", "z", 0, 2), ("x", "y", 0, 1))
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 4.2))
    artists = []
    low, high = points.min(axis=(0, 1)), points.max(axis=(0, 1))
    centre, half = (low + high) / 2, max(float((high - low).max()) / 2, 0.05) * 1.15
    for ax, (a, b, i, j) in zip(axes, views):
        ax.set_xlim(centre[i] - half, centre[i] + half)
        ax.set_ylim(centre[j] - half, centre[j] + half)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel(f"{a} [m]")
        ax.set_ylabel(f"{b} [m]")
        links = LineCollection([], lw=3, color="tab:blue")
        ax.add_collection(links)
        joints, = ax.plot([], [], "o", ms=4, color="tab:blue")
        trace, = ax.plot([], [], "-", lw=1, color="tab:orange")
        cross, = ax.plot([], [], "x", ms=10, color="tab:red")
        artists.append((links, joints, trace, cross, i, j))
    label = axes[0].text(0.02, 0.95, "", transform=axes[0].transAxes)

    def draw(f):
        out = []
        for links, joints, trace, cross, i, j in artists:
            xy = points[f][:, [i, j]]
            links.set_segments(xy[edges])
            joints.set_data(xy[:, 0], xy[:, 1])
            trace.set_data(tips[: f + 1, i], tips[: f + 1, j])
            cross.set_data([target[f, i]], [target[f, j]])
            out += [links, joints, trace, cross]
        label.set_text(f"t = {result.t[frames[f]]:.2f} s")
        return (*out, label)

    fig.suptitle(f"design {design}: the arm, its tip's path (orange), the reference (red)")
    _save_animation(fig, draw, range(len(frames)), path, fps)


def _save_animation(fig, draw, frames, path: Path, fps: int) -> None:
    """Write ``draw`` over ``frames`` as a GIF at ``path`` (Pillow), and close the figure."""
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig.tight_layout()
    FuncAnimation(fig, draw, frames=frames, blit=True).save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
