"""``omnitilt experiment surface-models``: the paper's Fig. 4 on the twin — quadric vs plane vs nearest-point.

Sequences (twin scenarios): the flat plate, the abdomen breathing (as the paper's in-vivo abdomen), the
abdomen with breathing off, and the forearm (cylinder of radius 3.5 cm). In each, the probe is placed
normal to the skin at the scenario's target, pressed ``--press-mm`` into it, and held still (zero joint
velocity) while both wrist D405s render ``--frames`` frame pairs at the camera rate, each with the
profile's noise, holes, gel and flying pixels, and with the twin's unknown mounting and arm errors.

Each pair goes through the backend's pipeline (``backend.perception.Perception`` with the backend's
configuration, ``backend.config``) once per model of the paper ("quadric", "plane", "nearest", each a
plain fit of the points the cameras see: the indentation refit off), once as the backend runs it (its
model with the indentation-aware refit, ``BACKEND_ROW``; no patch rmse: its surface is the skin without
the dimple, not the points), with the robot pose the FR3 reports; the paper's own formulation (eq. 4 by
``lstsq`` in {b}, eq. 5 at the tip, on the fused points within the pipeline's crop radius of the tip) is
a fifth row. ``perception.fit.max_rmse_m`` is relaxed to 50 mm (``RELAXED``) so that the plane reports
on the forearm too. Everything is measured in the backend's own frame (its reported pose and its
calibration): the twin's truth is brought into it through the true and the reported probe pose, so the
arm's calibration error (a rigid motion of the whole scene, which does not change a tilt) is not counted
as a perception error, and the mounting errors of the probe and the cameras are. Per model and sequence:

- point-fitting rmse: the fit's own inlier rmse, and the rmse of each model over the same patch: the
  fused points within the patch radius of the contact point (in the tangent plane of the true normal)
  and within the slab, that are *skin points*: their pixel shows skin in the artefact-free twin (the
  same seed and profile with depth noise, holes, flying pixels and gel turned off, ``CLEAN``) and its
  depth there lies within ``SKIN_BAND_M`` of this frame's. That keeps the skin as the cameras see it,
  the dimple the probe presses in included, and leaves out flying pixels, gel false depth and stray
  housing points, which no smooth surface should fit; the same over every fused point of the patch
  ("raw"). The paper's Fig. 4d, reported as the quadric's reduction relative to the plane (of the
  medians);
- frame-to-frame normal change (the paper's Fig. 4e). On the breathing abdomen it includes real motion:
  the true normal's own change is printed beside it, and the jitter column separates the two: the change
  of the estimate's error, ``|(n_k − t_k) − (n_k−1 − t_k−1)|`` for estimates n and true normals t;
- angular error against the twin's true normal (of the undeformed skin), which the paper could not
  measure.

The headline across seeds (``--seeds N``): per sequence and model the median frame-to-frame change and
the median error, the quadric's rmse reduction against the plane, and contact. The targets: the
quadric's median change (plain and as the backend runs it) below the top of the paper's range (1.09°)
on every sequence, and the paper's
two claims, per seed: the quadric fits the patch better than the plane (on the flat plate, where both
describe the plate, no worse than ``FLAT_TOLERANCE``), and its normal changes less from frame to frame
than the nearest-point normal; and that the probe stayed in contact.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from typing import Any

import numpy as np

from backend.config import BackendConfig, ConfigError, load_config
from backend.perception import Perception
from backend.perception.deprojection import deproject_pixels, grid_pixels
from backend.perception.fusion import fuse
from backend.perception.masking import mask_grid
from bus.calibration import load_calibration
from omnitilt.bench.perception import angle_deg, paper_normal
from omnitilt.experiments import _common as c

SCENE = "flat"  # the scenario whose file gives the first seed (every sequence's file says seed = 0)
#: sequence label → (scenario, scenario overrides applied before ``--set``)
SEQUENCES: dict[str, tuple[str, tuple[str, ...]]] = {
    "flat": ("flat", ()),
    "abdomen": ("abdomen", ("respiration.enabled=true",)),
    "abdomen-still": ("abdomen", ("respiration.enabled=false",)),
    "forearm": ("forearm", ()),
}
#: the paper's surface each sequence stands for (its in-vivo abdomen breathed)
PAPER_SURFACE = {"flat": "flat", "abdomen": "abdomen", "abdomen-still": "abdomen", "forearm": "forearm"}
MODELS = ("quadric", "plane", "nearest")
BACKEND_ROW = "backend (refit)"  # the pipeline as the backend runs it: its model and the indentation refit
PAPER_ROW = "paper eq. 4 in {b}"
ROWS = (*MODELS, BACKEND_ROW, PAPER_ROW)
RELAXED = ("perception.fit.max_rmse_m=0.05",)  # keep the plane on the forearm, to compare
FLAT_TOLERANCE = 0.01  # on a plane the quadric's patch rmse may exceed the plane's by this fraction
SKIN_BAND_M = 0.002  # a pixel within this of its artefact-free depth is a skin point (noise ≪ 2 mm)
#: the artefact-free twin: the camera artefacts that make points which are not skin turned off
CLEAN = (
    "cameras.subpixel_noise_px=0",
    "cameras.hole_fraction=0",
    "cameras.flying_pixel_fraction=0",
    "cameras.gel_hole_fraction=0",
    "cameras.gel_false_depth_fraction=0",
)
#: Fig. 4 of the paper: median rmse reduction of the quadric relative to the plane per surface, and the
#: range over the three surfaces of the median frame-to-frame normal change (degrees).
PAPER: dict[str, dict[str, Any]] = {
    "rmse_reduction_pct": {"flat": 13.2, "abdomen": 11.8, "forearm": 77.9},
    "normal_change_deg": {"quadric": (0.32, 1.09), "nearest": (5.09, 6.56)},
}


def _metrics() -> tuple[c.Metric, ...]:
    out = []
    top = PAPER["normal_change_deg"]["quadric"][1]
    for label in SEQUENCES:
        for m in (*MODELS, BACKEND_ROW):
            lo, hi = PAPER["normal_change_deg"].get("quadric" if m == BACKEND_ROW else m, (None, None))
            out.append(
                c.Metric(
                    f"{label}/{m}/change",
                    f"{label}: {m} Δn ° (median)",
                    f"{label} {m} Δn",
                    fmt=".3f",
                    paper=f"{lo:.2f}–{hi:.2f}" if lo is not None else "-",
                    goals=(c.Goal("mean", "<=", top),) if m in ("quadric", BACKEND_ROW) else (),
                )
            )
            out.append(
                c.Metric(
                    f"{label}/{m}/error", f"{label}: {m} error ° (median)", f"{label} {m} err", fmt=".3f"
                )
            )
        curved = label != "flat"
        out.append(
            c.Metric(
                f"{label}/claims",
                f"{label}: quadric fits {'better than' if curved else 'as well as'} the plane, changes less than nearest (1 yes)",
                f"{label} claims",
                fmt=".2f",  # a yes/no per seed: its mean is the fraction of seeds
                goals=(c.Goal("min", ">=", 1.0),),
            )
        )
        out.append(
            c.Metric(
                f"{label}/reduction",
                f"{label}: quadric vs plane patch rmse reduction %",
                f"{label} red. %",
                fmt=".1f",
                paper=f"{PAPER['rmse_reduction_pct'][PAPER_SURFACE[label]]:.1f}",
            )
        )
    out.append(
        c.Metric(
            "contact",
            "probe in contact in every frame (1 yes)",
            "contact",
            fmt=".0f",
            goals=(c.Goal("min", ">=", 1.0),),
        )
    )
    return tuple(out)


METRICS = _metrics()


def _pixels(frame: Any, per: Perception) -> tuple[np.ndarray, np.ndarray]:
    """The pipeline's own mask, stride grid and point budget for one frame: (rows, cols) of its points."""
    cfg = per.cfg
    grid = mask_grid(frame.depth, frame.color, frame.depth_scale_m, cfg.mask, stride=cfg.stride)
    return grid_pixels(grid, cfg.stride, cfg.max_points_per_camera)


def _fused(frames: dict[str, Any], clean: dict[str, Any], T_b_p: np.ndarray, per: Perception) -> tuple:
    """(fused points (N, 3) float64 in {b} as the pipeline fuses them (eq. 2, the points its fit crops
    from), skin (N,) bool: the pixel shows skin in the artefact-free frame ``clean`` and its depth lies
    within SKIN_BAND_M of this frame's)."""
    clouds, skin = [], []
    cfg = per.cfg
    for cid in ("left", "right"):
        f, g = frames[cid], clean[cid]
        rows, cols = _pixels(f, per)
        clouds.append(deproject_pixels(f.depth, f.K, f.depth_scale_m, rows, cols))
        shown = mask_grid(g.depth, g.color, g.depth_scale_m, cfg.mask, stride=1)[rows, cols]
        gap = np.abs(f.depth[rows, cols].astype(np.float64) - g.depth[rows, cols]) * f.depth_scale_m
        skin.append(shown & (gap <= SKIN_BAND_M))
    P = np.asarray(fuse(clouds[0], clouds[1], T_b_p, per.calibration), dtype=np.float64)
    return P, np.concatenate(skin)


def _median(x: list[float]) -> float | None:
    return float(np.median(x)) if x else None


def _iqr(x: list[float]) -> list[float] | None:
    return [float(v) for v in np.percentile(x, (25, 75))] if x else None


def _summary(row: dict[str, Any], truths: np.ndarray) -> dict[str, Any]:
    """Medians and series of one model's per-frame results (None entries: refused frames); ``truths``
    (T, 3) the true normals in the backend's frame."""
    normals = row["normal"]
    change, jitter, err = [], [], []
    for k, n in enumerate(normals):
        if n is None:
            continue
        err.append(angle_deg(n, truths[k]))
        if k > 0 and normals[k - 1] is not None:
            change.append(angle_deg(n, normals[k - 1]))
            e = (n - truths[k]) - (normals[k - 1] - truths[k - 1])
            jitter.append(math.degrees(float(np.linalg.norm(e))))
    rmse = [x * 1e3 for x in row["rmse_m"]]
    patch = [x * 1e3 for x in row["patch_rmse_m"]]
    raw = [x * 1e3 for x in row["raw_patch_rmse_m"]]
    return {
        "frames": len(err),
        "refused": len(normals) - len(err),
        "refusals": row["reasons"],
        "rmse_mm_median": _median(rmse),
        "patch_rmse_mm_median": _median(patch),
        "patch_rmse_mm_iqr": _iqr(patch),
        "raw_patch_rmse_mm_median": _median(raw),
        "normal_change_deg_median": _median(change),
        "normal_change_deg_iqr": _iqr(change),
        "jitter_deg_median": _median(jitter),
        "error_deg_median": _median(err),
        "error_deg_iqr": _iqr(err),
        "error_deg_p95": float(np.percentile(err, 95)) if err else None,
        "series": {
            "rmse_mm": rmse,
            "patch_rmse_mm": patch,
            "raw_patch_rmse_mm": raw,
            "normal_change_deg": change,
            "error_deg": err,
        },
    }


class _Still:
    """The twin of one sequence and its artefact-free double, the probe pressed in and held still."""

    def __init__(self, label: str, args: argparse.Namespace) -> None:
        from drivers.twin import IKError, ScenarioError, Twin, load_scenario

        scene, sets = SEQUENCES[label]
        try:
            self.scenario = load_scenario(scene, [*sets, *args.set], profile=args.profile)
            clean = load_scenario(scene, [*sets, *args.set, *CLEAN], profile=args.profile)
        except ScenarioError as exc:
            raise c.ExperimentError(f"{label}: scenario {scene!r}: {exc}") from None
        self.twin, self.clean = Twin(self.scenario), Twin(clean)
        try:
            for t in (self.twin, self.clean):
                t.place_probe(standoff_m=-args.press_mm / 1000.0)
        except IKError as exc:
            raise c.ExperimentError(f"{label}: the probe cannot be placed on the target: {exc}") from None

    def frames(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """This instant's frame pair of the twin and of its artefact-free double, by camera id."""
        return (
            {f.camera_id: f for f in self.twin.camera_frames()},
            {f.camera_id: f for f in self.clean.camera_frames()},
        )

    def truth_in_backend_frame(self) -> tuple[np.ndarray, np.ndarray, Any]:
        """(true normal (3,), true contact point (3,)) in the backend's {b} (moved by the reported
        pose's error, rigid with the probe), and the twin's truth."""
        truth = self.twin.truth()
        M = self.twin.reported_T_b_p() @ np.linalg.inv(self.twin.T_b_p)
        return M[:3, :3] @ truth.normal_b, M[:3, :3] @ truth.contact_b + M[:3, 3], truth

    def step(self, dt: float) -> None:
        hold = np.zeros(7)
        self.twin.step(dt, hold)
        self.clean.step(dt, hold)


def _sequence(
    label: str, args: argparse.Namespace, backend: BackendConfig, progress: c.Progress
) -> dict[str, Any]:
    """Render one still-probe sequence on the twin and run every model on each of its frame pairs."""
    still = _Still(label, args)
    twin, scenario = still.twin, still.scenario
    first = twin.truth()
    if not first.in_contact:
        raise c.ExperimentError(
            f"{label}: the probe pressed {args.press_mm} mm into the skin is not in contact "
            f"(true force {first.force_n:.2f} N); use a larger --press-mm"
        )
    calibration = load_calibration()  # the backend core's default calibration
    plain = dataclasses.replace(backend.perception.indentation, enabled=False)
    pipelines = {
        m: Perception(dataclasses.replace(backend.perception, model=m, indentation=plain), calibration)
        for m in MODELS
    }
    pipelines[BACKEND_ROW] = Perception(backend.perception, calibration)
    fit = backend.perception.fit
    R2, slab = fit.patch_radius_m**2, fit.slab_m
    crop2 = R2 + slab**2
    dt = 1.0 / twin.camera_hz
    breathing = scenario.respiration.enabled
    progress(
        twin.t,
        f"{label}: {scenario.description}; breathing {'on' if breathing else 'off'}; probe pressed "
        f"{args.press_mm:.1f} mm ({first.force_n:.2f} N), {args.frames} pairs at {twin.camera_hz:.0f} Hz",
    )
    rows: dict[str, dict[str, Any]] = {
        m: {"normal": [], "rmse_m": [], "patch_rmse_m": [], "raw_patch_rmse_m": [], "reasons": {}}
        for m in ROWS
    }
    truths, forces, contact, tips, n_points, n_patch, skin_fraction = [], [], [], [], [], [], []
    for k in range(args.frames):
        frames, clean = still.frames()
        normal_b, contact_b, truth = still.truth_in_backend_frame()
        T_b_p = twin.robot_state().T_b_p
        tip, view = T_b_p[:3, 3], -T_b_p[:3, 2]
        P, skin = _fused(frames, clean, T_b_p, pipelines["quadric"])
        d = P - contact_b
        h = d @ normal_b
        in_patch = (np.einsum("ij,ij->i", d, d) - h * h <= R2) & (np.abs(h) <= slab)
        raw, patch = P[in_patch], P[in_patch & skin]
        dt_tip = P - tip
        near = P[np.einsum("ij,ij->i", dt_tip, dt_tip) <= crop2]
        if min(len(patch), len(near)) < fit.min_points:
            raise c.ExperimentError(
                f"{label}, pair {k}: {len(patch)} fused skin points within the patch and {len(near)} near "
                f"the tip (of {len(P)}); at least min_points = {fit.min_points} of each are needed: the "
                "cameras do not see the contact"
            )
        for m, per in pipelines.items():
            res = per.process(frames, T_b_p)
            row = rows[m]
            if res.fit is None:
                row["normal"].append(None)
                reason = type(res.error).__name__
                row["reasons"][reason] = row["reasons"].get(reason, 0) + 1
                continue
            row["normal"].append(np.asarray(res.fit.normal, dtype=np.float64))
            row["rmse_m"].append(float(res.fit.rmse_m))
            if m != BACKEND_ROW:
                row["patch_rmse_m"].append(float(np.sqrt(np.mean(res.fit.residuals(patch) ** 2))))
                row["raw_patch_rmse_m"].append(float(np.sqrt(np.mean(res.fit.residuals(raw) ** 2))))
        rows[PAPER_ROW]["normal"].append(paper_normal(near, tip, view))
        truths.append(normal_b)
        forces.append(truth.force_n)
        contact.append(truth.in_contact)
        tips.append(tip)
        n_points.append(len(P))
        n_patch.append(len(raw))
        skin_fraction.append(len(patch) / len(raw) if len(raw) else math.nan)
        if (k + 1) % max(1, args.frames // 4) == 0 and k + 1 < args.frames:
            progress(twin.t, f"{label}: {k + 1} of {args.frames} pairs")
        still.step(dt)
    T = np.array(truths)
    truth_change = [angle_deg(a, b) for a, b in zip(T[1:], T[:-1])]
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "overrides": [*SEQUENCES[label][1], *args.set],
        "breathing": breathing,
        "shape": scenario.body.shape,
        "camera_mode": scenario.cameras.mode,
        "camera_hz": twin.camera_hz,
        "fused_points_median": float(np.median(n_points)),
        "patch_points_median": float(np.median(n_patch)),
        "patch_skin_fraction_median": float(np.median(skin_fraction)),
        "truth_normal_change_deg_median": _median(truth_change),
        "truth_normal_change_deg_iqr": _iqr(truth_change),
        "truth_normal_range_deg": float(max(angle_deg(t, T[0]) for t in T)),
        "force_n": [float(min(forces)), float(max(forces))],
        "in_contact_fraction": float(np.mean(contact)),
        "tip_motion_mm": float(np.max(np.linalg.norm(np.array(tips) - tips[0], axis=1)) * 1e3),
        "models": {m: _summary(row, T) for m, row in rows.items()},
        "truth_series": {"normal_change_deg": truth_change, "force_n": forces},
    }
    q = out["models"]["quadric"]["patch_rmse_mm_median"]
    p = out["models"]["plane"]["patch_rmse_mm_median"]
    out["rmse_reduction_pct"] = 100.0 * (1.0 - q / p) if q is not None and p else None
    qr = out["models"]["quadric"]["raw_patch_rmse_mm_median"]
    pr = out["models"]["plane"]["raw_patch_rmse_mm_median"]
    out["raw_rmse_reduction_pct"] = 100.0 * (1.0 - qr / pr) if qr is not None and pr else None
    qm = out["models"]["quadric"]
    progress(
        twin.t,
        f"{label}: done; quadric patch rmse {_fmt(q, '.3f')} mm (plane {_fmt(p, '.3f')}), "
        f"error {_fmt(qm['error_deg_median'], '.2f')}° median",
    )
    return out


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _range(values: list[float | None]) -> str:
    vals = [v for v in values if v is not None]
    return f"{min(vals):.2f}–{max(vals):.2f}°" if vals else "-"


def _claims(label: str, s: dict[str, Any]) -> dict[str, bool]:
    """The paper's two claims on one sequence, and contact (module docstring)."""
    m = s["models"]
    q, p = m["quadric"]["patch_rmse_mm_median"], m["plane"]["patch_rmse_mm_median"]
    out = {}
    if s["shape"] == "plane":  # a plane is a quadric: the extra terms can only fit noise
        out[f"{label}: quadric patch rmse within {FLAT_TOLERANCE:.0%} of the plane's"] = (
            q is not None and p is not None and q <= (1.0 + FLAT_TOLERANCE) * p
        )
    else:
        out[f"{label}: quadric patch rmse below the plane's"] = q is not None and p is not None and q < p
    qc, nc = m["quadric"]["normal_change_deg_median"], m["nearest"]["normal_change_deg_median"]
    out[f"{label}: quadric normal changes less than nearest-point"] = (
        qc is not None and nc is not None and qc < nc
    )
    out[f"{label}: probe in contact in every frame"] = s["in_contact_fraction"] == 1.0
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    try:
        backend = load_config(args.config, [*RELAXED, *args.backend_set])
    except ConfigError as exc:
        raise c.ExperimentError(f"backend configuration: {exc}") from None
    progress = c.Progress(args.quiet)
    sequences = {label: _sequence(label, args, backend, progress) for label in SEQUENCES}
    checks = {}
    for label, s in sequences.items():
        checks.update(_claims(label, s))
    fit = backend.perception.fit
    return {
        "frames": args.frames,
        "press_mm": args.press_mm,
        "stride": backend.perception.stride,
        "patch_radius_m": fit.patch_radius_m,
        "slab_m": fit.slab_m,
        "max_rmse_m": fit.max_rmse_m,
        "indentation_refit": backend.perception.indentation.enabled,
        "scenario_overrides": list(args.set),
        "backend_overrides": [*RELAXED, *args.backend_set],
        "source": "twin D405 frame pairs (drivers.twin), probe held still in contact",
        "paper": PAPER,
        "sequences": sequences,
        "checks": checks,
    }


def headline(res: dict[str, Any]) -> dict[str, float]:
    """The METRICS of one seed's result."""
    out: dict[str, float] = {}
    nan = math.nan
    for label, s in res["sequences"].items():
        for m in (*MODELS, BACKEND_ROW):
            r = s["models"][m]
            out[f"{label}/{m}/change"] = (
                nan if r["normal_change_deg_median"] is None else r["normal_change_deg_median"]
            )
            out[f"{label}/{m}/error"] = nan if r["error_deg_median"] is None else r["error_deg_median"]
        claims = [ok for name, ok in res["checks"].items() if name.startswith(f"{label}: quadric")]
        out[f"{label}/claims"] = float(all(claims))
        out[f"{label}/reduction"] = nan if s["rmse_reduction_pct"] is None else s["rmse_reduction_pct"]
    out["contact"] = float(all(s["in_contact_fraction"] == 1.0 for s in res["sequences"].values()))
    return out


def report(res: dict[str, Any]) -> None:
    first = next(iter(res["sequences"].values()))
    print(
        f"\n{res['frames']} twin frame pairs per sequence ({first['camera_mode']} at {first['camera_hz']:.0f} Hz), "
        f"probe pressed {res['press_mm']:.1f} mm and held still; stride {res['stride']}, patch radius "
        f"{res['patch_radius_m'] * 100:.1f} cm; indentation refit {'on' if res['indentation_refit'] else 'off'}; "
        f"max_rmse_m relaxed to {res['max_rmse_m'] * 1000:.0f} mm so that the plane reports on the forearm too"
    )
    print(
        "rmse: the fit's own inlier rmse; patch rmse: over the fused skin points (the pixel shows skin, within "
        f"{SKIN_BAND_M * 1000:.0f} mm of its artefact-free depth) within the patch radius of the contact (true "
        "tangent plane); raw: over every fused point there;\nΔn: frame-to-frame normal change; jitter: "
        "frame-to-frame change of the error against the true normal; err: angle to the true normal of the "
        "undeformed skin; all medians, in the backend's frame\n"
    )
    rows = []
    for label, s in res["sequences"].items():
        for m, r in s["models"].items():
            rows.append(
                [
                    label,
                    m,
                    f"{r['frames']}/{r['frames'] + r['refused']}",
                    _fmt(r["rmse_mm_median"], ".3f"),
                    _fmt(r["patch_rmse_mm_median"], ".3f"),
                    _fmt(r["raw_patch_rmse_mm_median"], ".3f"),
                    _fmt(r["normal_change_deg_median"], ".3f"),
                    _fmt(r["jitter_deg_median"], ".3f"),
                    _fmt(r["error_deg_median"], ".3f"),
                    _fmt(r["error_deg_p95"], ".3f"),
                ]
            )
        rows.append(
            [
                label,
                "true normal (twin)",
                "",
                "",
                "",
                "",
                _fmt(s["truth_normal_change_deg_median"], ".3f"),
                "",
                "",
                f"range {s['truth_normal_range_deg']:.2f}",
            ]
        )
    print(
        c.table(
            [
                "sequence",
                "model",
                "fits",
                "rmse mm",
                "patch rmse mm",
                "raw mm",
                "Δn °",
                "jitter °",
                "err °",
                "err p95 °",
            ],
            rows,
            "per sequence and model",
        )
    )
    print()
    ctx = [
        [
            label,
            s["breathing"],
            f"{s['force_n'][0]:.2f}–{s['force_n'][1]:.2f}",
            f"{100 * s['in_contact_fraction']:.0f} %",
            f"{s['tip_motion_mm']:.3f}",
            f"{s['fused_points_median']:.0f}",
            f"{s['patch_points_median']:.0f}",
            f"{100 * s['patch_skin_fraction_median']:.1f} %",
        ]
        for label, s in res["sequences"].items()
    ]
    print(
        c.table(
            [
                "sequence",
                "breathing",
                "true force N",
                "in contact",
                "tip motion mm",
                "fused points",
                "patch points",
                "skin points",
            ],
            ctx,
            "contact and points (medians)",
        )
    )
    print()
    seqs = res["sequences"]
    cmp_rows = []
    for label, s in seqs.items():
        cmp_rows.append(
            [
                f"quadric vs plane patch-rmse reduction, {label}",
                f"{_fmt(s['rmse_reduction_pct'], '.1f')} % (raw {_fmt(s['raw_rmse_reduction_pct'], '.1f')} %)",
                f"{PAPER['rmse_reduction_pct'][PAPER_SURFACE[label]]:.1f} %",
            ]
        )
    paper_three = ("flat", "abdomen", "forearm")
    still_three = ("flat", "abdomen-still", "forearm")
    for m in ("quadric", "nearest"):
        lo, hi = PAPER["normal_change_deg"][m]
        for which, names in (("flat, abdomen, forearm", paper_three), ("breathing off", still_three)):
            cmp_rows.append(
                [
                    f"frame-to-frame normal change, {m} ({which})",
                    _range([seqs[n]["models"][m]["normal_change_deg_median"] for n in names if n in seqs]),
                    f"{lo:.2f}–{hi:.2f}°",
                ]
            )
    cmp_rows.append(["normal error against the true normal", "above", "not measurable"])
    print(c.table(["median", "omnitilt (twin)", "paper (Fig. 4)"], cmp_rows, "beside the paper"))
    print("(the paper's abdomen was in vivo, breathing; its Fig. 4e surfaces were not moving)\n")
    for name, ok in res["checks"].items():
        print(f"  [{'yes' if ok else 'NO'}] {name}")


def plot(res: dict[str, Any], plots_dir: str, caption: str) -> None:
    """Fig. 4d/4e-style bars: median patch rmse per model and sequence, median normal change per model
    (with the true normal's own change), median error against the true normal; whiskers span the IQR."""
    plt = c.pyplot()
    colors = {
        "quadric": "tab:red",
        "plane": "tab:green",
        "nearest": "tab:blue",
        BACKEND_ROW: "tab:purple",
        PAPER_ROW: "tab:gray",
        "true normal": "black",
    }
    seqs = res["sequences"]
    labels = list(seqs)

    def bars(ax: Any, key: str, models: tuple[str, ...], ylabel: str, title: str) -> np.ndarray:
        width = 0.8 / len(models)
        tops = np.zeros(len(labels))
        for j, m in enumerate(models):
            med, lo, hi = [], [], []
            for s in labels:
                if m == "true normal":  # drawn where the surface moves (elsewhere it is 0 up to rounding)
                    moving = seqs[s]["breathing"]
                    v = seqs[s][f"truth_{key}_median"] if moving else None
                    q = seqs[s][f"truth_{key}_iqr"] if moving else None
                else:
                    r = seqs[s]["models"][m]
                    v, q = r[f"{key}_median"], r[f"{key}_iqr"]
                v = math.nan if v is None else v
                med.append(v)
                lo.append(v - q[0] if q else 0.0)
                hi.append(q[1] - v if q else 0.0)
            x = np.arange(len(labels)) + (j - (len(models) - 1) / 2) * width
            ax.bar(x, med, width, color=colors[m], alpha=0.75, label=m)
            ax.errorbar(x, med, yerr=[lo, hi], fmt="none", ecolor="0.2", elinewidth=0.8, capsize=2)
            tops = np.fmax(tops, np.array(med) + np.array(hi))
        ax.set_xticks(np.arange(len(labels)), labels)
        ax.set(ylabel=ylabel, title=title)
        ax.set_yscale("log")
        ax.grid(True, axis="y", alpha=0.3)
        return tops

    def legend(ax: Any) -> None:
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3)

    fig, axes = plt.subplots(1, 3, figsize=(17, 5.4))
    ax = axes[0]
    tops = bars(ax, "patch_rmse_mm", ("quadric", "plane"), "rmse over the patch, skin points (mm)", "(d)")
    for i, s in enumerate(labels):
        red = seqs[s]["rmse_reduction_pct"]
        paper = PAPER["rmse_reduction_pct"][PAPER_SURFACE[s]]
        text = f"{_fmt(red, '.1f')} %\n(paper {paper:.1f} %)"
        ax.annotate(text, (i, tops[i] * 1.15), ha="center", va="bottom", fontsize=8)
    ax.set_ylim(bottom=0.05, top=float(np.nanmax(tops)) * 4)
    ax.set_title("(d) point-fitting rmse; quadric's reduction vs the plane")
    legend(ax)
    ax = axes[1]
    bars(ax, "normal_change_deg", (*ROWS, "true normal"), "frame-to-frame normal change (°)", "")
    for m in ("quadric", "nearest"):
        lo, hi = PAPER["normal_change_deg"][m]
        ax.axhspan(lo, hi, color=colors[m], alpha=0.12, label=f"paper, {m} ({lo:.2f}–{hi:.2f}°)")
    ax.set_ylim(bottom=0.01, top=10.0)
    ax.set_title("(e) normal stability, probe still (bands: the paper's ranges)")
    legend(ax)
    ax = axes[2]
    bars(ax, "error_deg", ROWS, "angle to the true normal (°)", "normal error (twin ground truth)")
    legend(ax)
    fig.suptitle(
        f"surface models on the twin: {res['frames']} D405 frame pairs per sequence (bars: median, whiskers: IQR)"
    )
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.2, top=0.88, wspace=0.22)
    c.save_figure(fig, plots_dir, "surface_models_fig4.png", caption)
    plt.close(fig)


def main(argv: list[str]) -> int:
    p = c.parser("surface-models", __doc__, lockstep=False)
    p.add_argument(
        "--frames", type=int, default=150, help="frame pairs per sequence (default 150: 5 s at 30 Hz)"
    )
    p.add_argument(
        "--press-mm", type=float, default=2.0, help="how far the still probe is pressed into the skin (mm)"
    )
    args = c.parse(p, argv)
    if args.frames < 2:
        p.error(f"--frames must be at least 2 (a frame-to-frame change needs two), got {args.frames}")
    if not 0.0 <= args.press_mm <= 20.0:
        p.error(f"--press-mm must be in [0, 20] mm, got {args.press_mm}")
    return c.finish(args, sys.modules[__name__], "surface-models")
