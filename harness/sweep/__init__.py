"""`hhcal ablate` (harness.sweep): parameter sweeps over the study pipeline, in parallel, resumable, content-addressed.

    hhcal ablate --sweep SWEEP.toml --out DIR [--workers N] [--scheduler ADDRESS] [--max-cells K]

A sweep file (TOML, strict keys) names a base study and a [factors] table of lists, crossed:

    name = "pupil shift vs central order"      # optional, free text (also `description`)
    lens = "pancam_like"                       # built-in name, "name@scale" or a lens file
    scene = "ci_small.toml"                    # scene file (relative to this file) or shipped name
    seeds = [1, 2]                             # every cell runs once per seed (poses and noise follow it)
    models = ["ocam", "ame"]                   # optional: study keys of harness.pipeline
    corners = "truth"                          # any factor may also be given here as a constant
    noise_px = 0.1
    held_out_every = 0
    [scene_overrides]                          # optional: dotted scene keys, fixed for every cell
    "poses.tilt_deg" = [0.0, 40.0]
    [calib]                                    # optional: fixed calib.calibrate options per model
    ame = { nested = false }
    [factors]                                  # lists of levels, crossed in this order
    shift_scale = [0.0, 1.0, 2.0]              # multiplies the truth's b2, c2
    central_order = [4, 6]                     # polynomial order of the central fit (and AME's f_N)

Several crossed designs in one file: instead of [factors], a list of parts, each with a name,
its own constants (factors fixed for that part) and its own [parts.factors]; top-level
constants are shared by every part (a factor may be fixed at one level only). A cell two parts
share runs once and appears in both parts' rows:

    [[parts]]
    name = "shift_and_order"
    pose_mode = "near_far"
    [parts.factors]
    shift_scale = [0.0, 1.0]
    [[parts]]
    name = "observability"
    [parts.factors]
    distance_mm = [[1500.0, 3500.0], [500.0, 6000.0]]

The lens is a built-in name, "name@scale" or a lens file relative to the sweep file; without
one, the scene's lens. The scene's render.image_scale scales it (also for corners = "truth").

Factors (FACTORS in harness/sweep/factors.py): shift_scale, central_order, ame_variant ("both", "pupil": pupil shift
without the hyper-hemispherical polynomial, "hh": the two-region polynomial without the pupil),
rho_s ("optimised": the calibrator's search; "fixed": at the truth's value; or a number in px),
noise_px, corners ("truth": exact projections + noise, no rendering; "seeded"; "blind"), spp,
n_poses, distance_mm (a level is one range [lo, hi] or a list of ranges), pose_mode ("uniform"
or "near_far"), lens, held_out_every, tilt_deg (a range).

Distance and pose mode (issue 8): a uniform scene draws every board in the hull of the level's
ranges; a near_far scene puts one board per range on each line of sight, and a single range
[lo, hi] is split into a near and a far third in log distance ([lo, lo k], [hi / k, hi] with
k = (hi / lo)^(1/3)), so both modes span the same distances. `distance_spread` = hi / lo over all
ranges is the table's measure of it. With near_far, n_poses must be a multiple of the number of
ranges.

Work unit ("cell"): one factor combination at one seed. Its id is a hash of the complete study
config (truth lens parameters, the normalised scene, every study key and calib option), so
results are content-addressed: DIR/cells/<id>/ holds the cell's study (cell.json, summary.json
and the pipeline's files). A cell whose summary.json exists is never recomputed, so an
interrupted sweep continues where it stopped, and two sweeps sharing cells share the work.
After every run DIR/results.csv (one row per part, cell and seed: the part, the cell id, the
seed, every factor's effective value, distance_ranges_mm and distance_spread, corner_noise_px,
then the figures of the cell's summary.json: rms_central, rms_ame, improvement_percent, per
model rms_<m>, rms_nf_<m>, rms_hf_<m>, the ray-error percentiles angle_p50/p95/max_deg_<m>,
reproj_1m/10m_p95_px_<m>, ray_dist_p95_mm_<m>, fit_converged_<m>, and the pupil figures
pupil_c2, pupil_std_c2, pupil_std_r_o_edge_mm, pupil_test_p_value, pupil_verdict, ...; in the
sweep's order), DIR/timings.csv (kept apart: timings differ run to run) and DIR/report.md
(reports.ablation) are rebuilt atomically from the finished cells. Failed cells leave
DIR/cells/<id>/error.txt, are listed in the report, retried on the next run, and make the exit
status 1.

Execution: a local process pool (--workers, default the CPU count; 1 runs in this process), or
a Dask cluster (--scheduler tcp://host:port, dask.distributed). Workers write into DIR/cells/<id>/
directly when they share DIR's file system; when they do not, the client writes the summary
it gets back, so results.csv is complete either way (the per-cell detail files then stay with
the worker). Workers run with one BLAS thread each.
"""
from __future__ import annotations
