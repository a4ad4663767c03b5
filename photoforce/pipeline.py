"""Run the stages a scene asks for over a folder of frames.

Per frame: read → walls (only when the scene has walls) → detect → contacts
→ solve (f_n only for a frictionless scene) → stress. Across frames: track
(only with more than one good frame). One bad frame is recorded in the
summary with its one-line error and the others go on. Outputs in OUT::

    scene.toml                the scene used (its TOML)
    frames/<frame>.h5         tables grains, contacts, frame (stress) + scene + stages
    tables/<frame>_grains.csv, tables/<frame>_contacts.csv
    tracks.csv                frame, id, track_id (several frames)
    summary.csv               one row per frame: status, message, counts, Γ, τ, seconds

Every file is written atomically; a rerun skips frames whose store exists and
was made with the same scene (``resume``), so an interrupted run loses nothing.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from photoforce import contacts as contact_stage
from photoforce import correlation, detect, io, solve, stress, theory, track
from photoforce.config import Scene
from photoforce.executor import Executor, SerialExecutor
from photoforce.store import read_store, write_store
from photoforce.tables import WALL

log = logging.getLogger(__name__)


def frame_stages(scene: Scene) -> list[str]:
    """The per-frame stages this scene needs, in order."""
    stages = ["read"]
    if scene.walls:
        stages.append("walls")
    return stages + ["detect", "contacts", "solve", "stress"]


def _stressed(grains: pd.DataFrame, contacts: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Grain stress where every contact of a grain was solved; NaN for the other grains.

    Returns the grain table with the tensor columns and ``stress_valid``, and the
    whole-frame stress over the valid grains.
    """
    solved = contacts["solved"].to_numpy(dtype=bool)
    valid = (grains["flag"] == "") & ~grains["id"].isin(contacts.loc[~solved, "i"])
    used = contacts[solved & contacts["i"].isin(grains.loc[valid, "id"])]
    per_grain = stress.grain_stress(grains[["id", "x", "y", "r"]], used)
    per_grain = per_grain[valid.to_numpy()]
    columns = ["sxx", "sxy", "syx", "syy", "gamma", "tau", "angle"]
    merged = grains.merge(per_grain[["id"] + columns], on="id", how="left")
    merged["stress_valid"] = valid.to_numpy()
    whole = stress.frame_stress(per_grain) if len(per_grain) else pd.DataFrame()
    return merged, whole


def process_frame(frame: io.Frame, scene: Scene, out_dir: Path, executor: Executor) -> dict:
    """Run the stages after reading on one frame and write its outputs; returns a summary row."""
    start = time.perf_counter()
    grains = detect.detect_disks(frame.particle, scene)
    walls = detect.detect_walls(frame.particle, scene, grains=grains) if scene.walls else None
    grains = detect.mark_edges(grains, frame.particle.shape, scene, walls)
    found = contact_stage.find_contacts(grains, frame.fringe, scene, walls=walls)
    grains, contacts = solve.solve_frame(
        frame.fringe, grains, found, scene, executor=executor, saturated=frame.saturated
    )
    grains, whole = _stressed(grains, contacts)
    meta = {
        "scene_toml": scene.to_toml(),
        "stages": frame_stages(scene),
        "source": [str(p) for p in frame.paths],
        "walls_px": walls or {},
    }
    write_store(
        out_dir / "frames" / f"{frame.name}.h5",
        {"grains": grains, "contacts": contacts, "frame": whole},
        meta,
    )
    io.write_csv(out_dir / "tables" / f"{frame.name}_grains.csv", grains)
    io.write_csv(out_dir / "tables" / f"{frame.name}_contacts.csv", contacts)
    row = whole.iloc[0] if len(whole) else {}
    return {
        "frame": frame.name,
        "status": "ok",
        "message": "",
        "n_grains": len(grains),
        "n_contacts": int((contacts["j"] != WALL).sum() // 2 + (contacts["j"] == WALL).sum()),
        "n_flagged": int((grains["flag"] != "").sum()),
        "gamma": float(row.get("gamma", np.nan)),
        "tau": float(row.get("tau", np.nan)),
        "seconds": round(time.perf_counter() - start, 3),
    }


def _finished(store: Path, scene: Scene) -> bool:
    if not store.exists():
        return False
    try:
        _, meta = read_store(store)
    except ValueError:
        return False
    return meta.get("scene_toml") == scene.to_toml()


def run_folder(
    folder: str | Path,
    out_dir: str | Path,
    scene: Scene,
    *,
    executor: Executor | None = None,
    resume: bool = True,
) -> pd.DataFrame:
    """Reduce every frame of ``folder`` into ``out_dir``; returns the summary table."""
    folder, out_dir = Path(folder), Path(out_dir)
    executor = executor or SerialExecutor()
    io.atomic_write_text(out_dir / "scene.toml", scene.to_toml())
    rows = []
    for ref, frame in io.iter_frames(folder, scene):
        store = out_dir / "frames" / f"{ref.name}.h5"
        if resume and _finished(store, scene):
            log.info("%s: done before, skipped", ref.name)
            rows.append({"frame": ref.name, "status": "ok", "message": "done before"})
            continue
        try:
            if isinstance(frame, io.FrameError):
                raise frame
            rows.append(process_frame(frame, scene, out_dir, executor))
        except (ValueError, OSError) as exc:
            log.warning("%s: %s", ref.name, exc)
            rows.append({"frame": ref.name, "status": "error", "message": str(exc)})
    summary = pd.DataFrame(rows)
    good = summary.loc[summary["status"] == "ok", "frame"].tolist()
    if len(good) > 1:
        tables = [read_store(out_dir / "frames" / f"{name}.h5")[0]["grains"] for name in good]
        linked = track.link_frames(tables)
        tracks = pd.concat(
            [
                t.assign(frame=name)[["frame", "id", "track_id"]]
                for name, t in zip(good, linked, strict=True)
            ],
            ignore_index=True,
        )
        io.write_csv(out_dir / "tracks.csv", tracks)
    io.write_csv(out_dir / "summary.csv", summary)
    return summary


def read_run(out_dir: str | Path) -> list[tuple[pd.DataFrame, pd.DataFrame]]:
    """The (grains, contacts) of every frame a :func:`run_folder` output holds, in order."""
    stores = sorted((Path(out_dir) / "frames").glob("*.h5"), key=lambda p: io.natural_key(p.name))
    if not stores:
        raise ValueError(f"{out_dir}: no frames/*.h5 stores (not a photoforce run output)")
    tables = [read_store(p)[0] for p in stores]
    return [(t["grains"], t["contacts"]) for t in tables]


def correlate_state(
    frames: list[tuple[pd.DataFrame, pd.DataFrame]], *, friction: float, c: float = 2.0
) -> tuple[dict[str, pd.DataFrame], dict]:
    """S(q)K(γ) of frames of one state, each a (grains, contacts) pair with forces.

    Grain stress comes from :func:`stress.grain_stress`; only grains with every
    contact solved enter (``stress_valid`` where present). The analysed window is
    the open rectangle that the grain centres of every frame fill (Hann taper,
    trusted q > 2π/L), in the principal frame of the summed Σ. Returns the tables
    ``radial`` (S and S·K against qD) and ``cuts`` (along qx′ = 0 and qy′ = 0),
    and a dict of the numbers: z of non-rattlers, z_iso, γ, τ/γ, K(γ), fitted ξ.
    """
    per_frame, whole = [], []
    for grains, contacts in frames:
        valid = np.ones(len(grains), dtype=bool)
        if "stress_valid" in grains:
            valid = grains["stress_valid"].to_numpy(dtype=bool)
        used = contacts[contacts["i"].isin(grains["id"][valid]) & np.isfinite(contacts["f_n"])]
        table = stress.grain_stress(grains[["id", "x", "y", "r"]], used)[valid]
        per_frame.append(table)
        whole.append(stress.frame_stress(table))
    lo = np.max([[t["x"].min(), t["y"].min()] for t in per_frame], axis=0)
    hi = np.min([[t["x"].max(), t["y"].max()] for t in per_frame], axis=0)
    pad = np.mean([t["r"].mean() for t in per_frame])
    window = (lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)
    sigma = sum(stress.stress_tensor(w.iloc[0]) for w in whole)
    factor = correlation.to_principal(
        correlation.average_frames(
            [correlation.structure_factor(t, window=window) for t in per_frame]
        ),
        sigma,
    )
    z = stress.mean_contact_number(
        pd.concat([g.assign(frame=k) for k, (g, _) in enumerate(frames)], ignore_index=True),
        pd.concat(
            [c.assign(frame=k)[np.isfinite(c["f_n"])] for k, (_, c) in enumerate(frames)],
            ignore_index=True,
        ),
        min_contacts=3 if friction == 0 else 2,
    )
    z_iso = correlation.z_iso(friction)
    k = float(correlation.k_factor(factor.gamma, z=z, z_iso=z_iso, c=c))
    radial = correlation.radial_average(factor)
    radial["sk"] = radial["s"] * k
    cut = correlation.cuts(factor)
    cut["sk"] = cut["s"] * k
    qx, qy = np.meshgrid(factor.qx, factor.qy, indexing="ij")
    trusted = factor.trusted()
    q_grid, s_grid = np.hypot(qx, qy)[trusted], factor.s[trusted]
    n_grains = sum(len(t) for t in per_frame)
    trace = float(np.trace(sigma))
    s1_minus_s2 = float(np.hypot(sigma[0, 0] - sigma[1, 1], 2 * sigma[0, 1]))
    numbers = {
        "frames": len(frames),
        "grains_per_frame": n_grains / len(frames),
        "window_m": window,
        "z": z,
        "z_iso": z_iso,
        "c": c,
        "gamma_per_grain": factor.gamma,
        "tau_over_gamma": s1_minus_s2 / trace,
        "K": k,
        "principal_angle_rad": factor.angle,
        "isotropic_fit_at_K_gamma": theory.fit_isotropic(q_grid, s_grid, k=k),
        "isotropic_fit_free": theory.fit_isotropic(q_grid, s_grid),
    }
    return {"radial": radial, "cuts": cut}, numbers
