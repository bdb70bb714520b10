"""Blind detection against truth on the random suite (issue 16, part 3): per 10-degree zenith bin.

Truth is the point here: every figure compares the detector's corners with the rendered set's
truth.csv. Tables carry a `seed` column (one random lens and scene per seed, harness.robustness),
so many cases pool into one table.

- Boards: "whole" when every corner of the board is visible (inside the image circle and on the
  sensor), else "cut" (the rim of the image circle, or the sensor's edge, cuts it).
- A detection is correct when the truth corner nearest to it (same seed and pose, by pixel
  distance) carries its reported id and lies within WRONG_ID_FRACTION of a square of it (the
  square: the distance from that truth corner to its nearest grid neighbour, px); anything else is
  a wrong id. Found = a visible corner with a correct detection.
- Per bin of the truth zenith: visible and found corners of whole boards and of cut boards, their
  rates, wrong ids (binned by the nearest truth corner), the RMS per coordinate (SPEC 7,
  sqrt(mean(du^2 + dv^2) / 2)) of the correct detections against truth, the detector's own median
  sigma_px there, and their ratio; beside it the RMS of sigma_px (sigma_rms: what the RMS error
  is, E[err^2] = mean sigma_i^2, where sigma varies over the bin, and the median is not: the
  median of a right-skewed sigma lies below its RMS), RMS / sigma_rms, and z_rms, the RMS per
  coordinate of err / sigma_px (1 where every corner's sigma is right).

checks() gives the issue's checks with their numbers: the whole boards' corners found to 120
degrees (>= 0.95, pooled over the bins), wrong ids (0), RMS <= 1.5x the median sigma_px in every
bin that holds at least MIN_RMS_CORNERS correct detections (the issue's measure, judged; the
RMS-of-sigma measures are reported beside it); for ChArUco boards, all visible
corners (whole and cut boards) found to 125 degrees (>= 0.80). The rates pool whole bins, up to the
last bin edge at or below the limit: 120 degrees for both with 10-degree bins (the 120-130 bin is
in the table beside them).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from common.atomic import atomic_path
from common.errors import HhcalError
from common.tables import write_table

WRONG_ID_FRACTION = 0.5
BIN_COLUMNS = ["zenith_lo", "zenith_hi", "whole_visible", "whole_found", "whole_rate", "cut_visible", "cut_found",
               "cut_rate", "detected", "wrong_ids", "rms_coord", "sigma_median", "rms_over_sigma", "sigma_rms",
               "rms_over_sigma_rms", "z_rms"]
RATE_TO_DEG, MIN_RATE, SIGMA_FACTOR = 120.0, 0.95, 1.5
CHARUCO_TO_DEG, CHARUCO_MIN_RATE = 125.0, 0.80
MIN_RMS_CORNERS = 20     # bins with fewer correct detections are reported, not judged: with 20 corners (40
                         # coordinates) an RMS 1.5x a right sigma has chi-square odds below 1e-5
KEYS = ["seed", "pose"]


def _need(df, cols, what):
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise HhcalError(f"{what} table lacks column {', '.join(missing)}")


def square_px(truth: pd.DataFrame) -> pd.Series:
    """Per truth row: distance (px) to its nearest grid neighbour with a finite projection."""
    out = pd.Series(np.nan, index=truth.index)
    for _, t in truth.groupby(KEYS):
        t = t.sort_values("corner")
        nx, ny = t["X"].nunique(), t["Y"].nunique()
        g = t[["u", "v"]].to_numpy(dtype=float).reshape(ny, nx, 2)
        best = np.full((ny, nx), np.inf)
        for axis in (0, 1):
            d = np.linalg.norm(np.diff(g, axis=axis), axis=-1)
            d = np.where(np.isfinite(d), d, np.inf)
            lo = [slice(None), slice(None)]
            hi = [slice(None), slice(None)]
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            best[tuple(lo)] = np.minimum(best[tuple(lo)], d)
            best[tuple(hi)] = np.minimum(best[tuple(hi)], d)
        out[t.index] = np.where(np.isfinite(best), best, np.nan).ravel()
    return out


def label_detections(truth: pd.DataFrame, corners: pd.DataFrame, frac: float = WRONG_ID_FRACTION) -> pd.DataFrame:
    """The detections with the nearest truth corner (nearest, dist px, square px), wrong (bool),
    and for correct ones du, dv against their truth; zenith_deg of the nearest truth corner."""
    _need(truth, KEYS + ["corner", "X", "Y", "u", "v", "zenith_deg"], "truth")
    _need(corners, KEYS + ["corner", "u", "v"], "detections")
    truth = truth.reset_index(drop=True)
    truth = truth.assign(square=square_px(truth))
    parts = []
    for key, det in corners.groupby(KEYS):
        t = truth[(truth["seed"] == key[0]) & (truth["pose"] == key[1])]
        t = t[np.isfinite(t["u"]) & np.isfinite(t["v"])]
        det = det.copy()
        if t.empty:
            det["nearest"], det["dist"], det["square"], det["zenith_deg"] = -1, np.inf, np.nan, np.nan
        else:
            tu = t[["u", "v"]].to_numpy()
            d = np.linalg.norm(det[["u", "v"]].to_numpy()[:, None, :] - tu[None], axis=-1)
            k = np.argmin(d, axis=1)
            det["nearest"] = t["corner"].to_numpy()[k]
            det["dist"] = d[np.arange(len(det)), k]
            det["square"] = t["square"].to_numpy()[k]
            det["zenith_deg"] = t["zenith_deg"].to_numpy()[k]
        parts.append(det)
    cols = list(corners.columns) + ["nearest", "dist", "square", "zenith_deg"]
    lab = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)
    ok = (lab["nearest"].to_numpy() == lab["corner"].to_numpy()) & (lab["dist"].to_numpy() < frac * lab["square"].to_numpy())
    lab["wrong"] = ~ok
    own = lab.merge(truth[KEYS + ["corner", "u", "v"]].rename(columns={"u": "u_true", "v": "v_true"}),
                    on=KEYS + ["corner"], how="left")
    lab["du"] = np.where(ok, own["u"].to_numpy() - own["u_true"].to_numpy(), np.nan)
    lab["dv"] = np.where(ok, own["v"].to_numpy() - own["v_true"].to_numpy(), np.nan)
    return lab


def visible_corners(truth: pd.DataFrame, labelled: pd.DataFrame) -> pd.DataFrame:
    """Visible truth corners with board ("whole" / "cut"), found (a correct detection) and sigma_px."""
    _need(truth, KEYS + ["corner", "visible", "zenith_deg"], "truth")
    truth = truth.reset_index(drop=True)
    whole = truth.groupby(KEYS)["visible"].transform("min").astype(bool)
    vis = truth.assign(board=np.where(whole, "whole", "cut"))[truth["visible"].astype(bool)]
    good = labelled[~labelled["wrong"]]
    cols = KEYS + ["corner", "du", "dv"] + (["sigma_px"] if "sigma_px" in good else [])
    m = vis[KEYS + ["corner", "zenith_deg", "board"]].merge(good[cols], on=KEYS + ["corner"], how="left")
    m["found"] = m["du"].notna()
    return m


def bin_table(truth: pd.DataFrame, corners: pd.DataFrame, bin_deg: float = 10.0) -> pd.DataFrame:
    """One row per zenith bin holding visible corners or detections (see the module docstring)."""
    lab = label_detections(truth, corners)
    vis = visible_corners(truth, lab)
    edges = np.arange(0.0, 180.0 + bin_deg, bin_deg)
    vb = np.digitize(vis["zenith_deg"], edges) - 1
    db = np.digitize(lab["zenith_deg"].fillna(-1.0), edges) - 1
    rows = []
    for b in sorted(set(vb.tolist()) | set(db[db >= 0].tolist())):
        g, d = vis[vb == b], lab[db == b]
        row = dict(zenith_lo=edges[b], zenith_hi=edges[b] + bin_deg)
        for kind in ("whole", "cut"):
            k = g[g["board"] == kind]
            row[f"{kind}_visible"], row[f"{kind}_found"] = len(k), int(k["found"].sum())
            row[f"{kind}_rate"] = k["found"].mean() if len(k) else np.nan
        hit = d[~d["wrong"]]
        row["detected"], row["wrong_ids"] = len(hit), int(d["wrong"].sum())
        row["rms_coord"] = float(np.sqrt(np.mean(hit["du"] ** 2 + hit["dv"] ** 2) / 2)) if len(hit) else np.nan
        row["sigma_median"] = float(hit["sigma_px"].median()) if len(hit) and "sigma_px" in hit else np.nan
        row["rms_over_sigma"] = row["rms_coord"] / row["sigma_median"] if len(hit) else np.nan
        if len(hit) and "sigma_px" in hit:
            s = hit["sigma_px"].to_numpy(dtype=float)
            row["sigma_rms"] = float(np.sqrt(np.mean(s ** 2)))
            row["rms_over_sigma_rms"] = row["rms_coord"] / row["sigma_rms"]
            row["z_rms"] = float(np.sqrt(np.mean((hit["du"] ** 2 + hit["dv"] ** 2) / s ** 2) / 2))
        else:
            row["sigma_rms"] = row["rms_over_sigma_rms"] = row["z_rms"] = np.nan
        rows.append(row)
    return pd.DataFrame(rows, columns=BIN_COLUMNS)


BOARD_COLUMNS = ["seed", "pose", "board", "visible", "found", "wrong_ids", "zenith_min", "zenith_max", "ok", "reason"]


def board_table(truth: pd.DataFrame, corners: pd.DataFrame, report: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per board (seed, pose): whole or cut, visible / found corners, wrong ids, the
    visible corners' zenith range, and the detector's own verdict (ok, reason) from its report."""
    lab = label_detections(truth, corners)
    vis = visible_corners(truth, lab)
    g = vis.groupby(KEYS)
    out = pd.DataFrame({"board": g["board"].first(), "visible": g.size(), "found": g["found"].sum(),
                        "zenith_min": g["zenith_deg"].min(), "zenith_max": g["zenith_deg"].max()})
    out["wrong_ids"] = lab.groupby(KEYS)["wrong"].sum().reindex(out.index).fillna(0).astype(int)
    out = out.reset_index()
    if report is not None:
        out = out.merge(report[KEYS + ["ok", "reason"]], on=KEYS, how="left")
    else:
        out["ok"], out["reason"] = np.nan, ""
    return out[BOARD_COLUMNS]


def _pooled(table, kinds, to_deg):
    upto = table[table["zenith_hi"] <= to_deg]
    vis = sum(upto[f"{k}_visible"].sum() for k in kinds)
    return float(sum(upto[f"{k}_found"].sum() for k in kinds) / vis) if vis else np.nan


def checks(table: pd.DataFrame) -> dict:
    """The issue's checks on a bin table, each with its number and whether it holds: the share of
    the visible corners of whole boards found to RATE_TO_DEG, pooled over the bins (the lowest bin
    beside it, not judged: a bin of a few corners is binomial noise); wrong ids; the RMS against
    MIN_RMS_CORNERS' bins; and for ChArUco suites the share of all visible corners (whole and cut
    boards) found to CHARUCO_TO_DEG."""
    upto = table[(table["zenith_hi"] <= RATE_TO_DEG) & (table["whole_visible"] > 0)]
    pooled = _pooled(table, ("whole",), RATE_TO_DEG)
    worst = upto.loc[upto["whole_rate"].idxmin()] if len(upto) else None
    have = table[table["detected"] >= MIN_RMS_CORNERS]
    ratio = have.loc[have["rms_over_sigma"].idxmax()] if len(have) else None
    zmax = have.loc[have["z_rms"].idxmax()] if len(have) and have["z_rms"].notna().any() else None
    cut = table["cut_visible"].sum()
    every = _pooled(table, ("whole", "cut"), CHARUCO_TO_DEG)
    return {
        "whole_rate_pooled": pooled, "rate_ok": bool(pooled >= MIN_RATE),
        "whole_rate_min": float(worst["whole_rate"]) if worst is not None else np.nan,
        "whole_rate_min_bin": f"{worst['zenith_lo']:.0f}-{worst['zenith_hi']:.0f}" if worst is not None else "",
        "wrong_ids": int(table["wrong_ids"].sum()), "ids_ok": bool(table["wrong_ids"].sum() == 0),
        "rms_over_sigma_max": float(ratio["rms_over_sigma"]) if ratio is not None else np.nan,
        "rms_over_sigma_bin": f"{ratio['zenith_lo']:.0f}-{ratio['zenith_hi']:.0f}" if ratio is not None else "",
        "rms_ok": bool(ratio is not None and ratio["rms_over_sigma"] <= SIGMA_FACTOR),
        "rms_over_sigma_rms_max": float(have["rms_over_sigma_rms"].max()) if len(have) else np.nan,
        "z_rms_max": float(zmax["z_rms"]) if zmax is not None else np.nan,
        "z_rms_bin": f"{zmax['zenith_lo']:.0f}-{zmax['zenith_hi']:.0f}" if zmax is not None else "",
        "cut_rate": float(table["cut_found"].sum() / cut) if cut else np.nan,
        "all_rate_to_charuco_deg": every, "charuco_rate_ok": bool(every >= CHARUCO_MIN_RATE),
    }


def markdown(table: pd.DataFrame) -> str:
    lines = ["| zenith (deg) | whole: visible | found | rate | cut: visible | found | rate | wrong ids | RMS px "
             "| median sigma_px | RMS / median sigma | RMS sigma_px | RMS / RMS sigma | RMS(err/sigma) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table.itertuples():
        lines.append(f"| {r.zenith_lo:.0f}-{r.zenith_hi:.0f} | {r.whole_visible} | {r.whole_found} | {r.whole_rate:.2f} | "
                     f"{r.cut_visible} | {r.cut_found} | {r.cut_rate:.2f} | {r.wrong_ids} | {r.rms_coord:.3f} | "
                     f"{r.sigma_median:.3f} | {r.rms_over_sigma:.2f} | {r.sigma_rms:.3f} | {r.rms_over_sigma_rms:.2f} | "
                     f"{r.z_rms:.2f} |")
    return "\n".join(lines)


def plot(table: pd.DataFrame, path, title: str) -> None:
    """PNG: detection rates (whole, cut boards) and RMS beside 1.5x the median sigma_px, per bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mid = 0.5 * (table["zenith_lo"] + table["zenith_hi"])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a1.plot(mid, table["whole_rate"], "o-", label="boards wholly visible")
    a1.plot(mid, table["cut_rate"], "s--", label="boards cut by the rim")
    a1.axhline(MIN_RATE, color="k", lw=0.8, ls=":", label=f"{MIN_RATE:.0%} target (to {RATE_TO_DEG:.0f} deg)")
    a1.set_ylabel("found / visible corners")
    a1.set_ylim(0, 1.05)
    for x, n in zip(mid, table["wrong_ids"]):
        if n:
            a1.annotate(str(n), (x, 0.05), ha="center", color="r", fontsize=8)
    if table["wrong_ids"].any():
        a1.plot([], [], " ", label="red: wrong ids in the bin")
    a1.legend(fontsize=8, loc="lower left")
    a1.set_title(title)
    a2.plot(mid, table["rms_coord"], "o-", label="RMS per coordinate vs truth")
    a2.plot(mid, SIGMA_FACTOR * table["sigma_median"], "s:", label=f"{SIGMA_FACTOR}x median reported sigma_px")
    a2.plot(mid, table["sigma_rms"], "^--", label="RMS of the reported sigma_px")
    a2.set_xlabel("true zenith angle (deg)")
    a2.set_ylabel("px")
    a2.set_ylim(bottom=0)
    a2.legend(fontsize=8)
    for a in (a1, a2):
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write(table: pd.DataFrame, out_dir, name: str, title: str) -> Path:
    """out_dir/name.csv and out_dir/name.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_table(table, out / f"{name}.csv")
    plot(table, out / f"{name}.png", title)
    return out
