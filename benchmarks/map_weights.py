"""What weighting each channel by its map's distance to the calibration samples could give.

    python benchmarks/calibration.py --patterns crossed   # the maps and held-out runs first
    python benchmarks/map_weights.py [--work DIR] [--pattern crossed]

On the +-5 deg zigzag's maps (``maps_zz5.json``) and the held-out ``circle5`` and ``steps5``
runs of :mod:`benchmarks.calibration`, at the true poses: the residual of the readings by the
distance d from each sensor's point to the nearest calibration sample of that sensor (inside
the maps), then one weighted least-squares step from the truth (the error a solver's fix
makes, linearized) with uniform weights (what the solvers do) and with 1 / (noise^2 + a d^2),
d exact or at the centre of cells 1, 0.5 or 0.25 knot steps wide.  RMSE / bound x / y and the
max (um) inside the maps.  An experiment, not a figure the code gives: the solvers weigh every
channel inside the maps alike.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from magpipe.field.kernels import predict_many
from magpipe.field.model import load_model


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path(__file__).parent / ".calibration")
    ap.add_argument("--pattern", default="crossed")
    a = ap.parse_args(argv)
    w = a.work / a.pattern
    m = load_model(w / "maps_zz5.json")
    arr = m.arrays()
    sxy, ch_s, n_s, n_c = arr.sensor_xy, arr.ch_sensor, arr.sensor_xy.shape[0], len(m.channels)
    origin, step = arr.map_origin, float(arr.map_step)

    def world(df):
        c, s = np.cos(df.theta_rad.values), np.sin(df.theta_rad.values)
        x, y = df.x_mm.values, df.y_mm.values
        px = [x + c * sxy[i, 0] - s * sxy[i, 1] for i in range(n_s)]
        py = [y + s * sxy[i, 0] + c * sxy[i, 1] for i in range(n_s)]
        return np.stack([np.stack([px[i], py[i]], 1) for i in range(n_s)], 1)

    trees = [cKDTree(p) for p in world(pd.read_parquet(w / "zz5.parquet")).transpose(1, 0, 2)]
    noise = np.asarray(m.noise_v)
    for run in ("circle5", "steps5"):
        df = pd.read_parquet(w / f"{run}.parquet")
        poses = np.ascontiguousarray(df[["x_mm", "y_mm", "theta_rad"]].values)
        h, jac = np.empty((len(df), n_c)), np.empty((len(df), n_c, 3))
        out = np.zeros((len(df), n_s), np.int64)
        predict_many(poses, *arr, h, jac, out)
        r = df[list(m.channels)].values - h
        inside = ~out.any(axis=1)
        pts = world(df)
        d = np.stack([trees[i].query(pts[:, i], k=1)[0] for i in range(n_s)], 1)
        print(f"{run}: {inside.mean():.0%} inside the maps; residual rms by distance to the samples")
        dc = d[:, ch_s]
        for lo, hi in zip((0, 0.25, 0.5, 0.75, 1.0), (0.25, 0.5, 0.75, 1.0, 1.5), strict=True):
            sel = (dc >= lo) & (dc < hi) & inside[:, None]
            if sel.sum() > 20:
                rms = 1e3 * np.sqrt(np.mean(r[sel] ** 2))
                print(f"  d {lo:.2f}-{hi:.2f} mm: {sel.sum():6d} readings, {rms:.2f} mV")
        ex = np.maximum(r[inside] ** 2 - noise**2, 0.0)
        a2 = float(np.sum(ex * dc[inside] ** 2) / np.sum(dc[inside] ** 4))
        print(f"  map error ~ sqrt(a) d, a = {1e6 * a2:.1f} mV^2/mm^2")
        crb = np.linalg.inv(np.einsum("nci,ncj->nij", jac[inside], jac[inside]) / 1e-6)
        bx, by = np.sqrt(crb[:, 0, 0].mean()), np.sqrt(crb[:, 1, 1].mean())
        cases = [("uniform", None)]
        for res in (1.0, 0.5, 0.25):
            g = step * res
            cen = (np.floor((pts - origin[None]) / g) + 0.5) * g + origin[None]
            dcell = np.stack([trees[i].query(cen[:, i], k=1)[0] for i in range(n_s)], 1)
            cases.append((f"cells {res:g} step", dcell))
        cases.insert(1, ("d exact", d))
        for name, dd in cases:
            var = np.broadcast_to(noise**2, r.shape) if dd is None else noise**2 + a2 * dd[:, ch_s] ** 2
            wt = 1.0 / var[inside]
            lhs = np.einsum("nci,nc,ncj->nij", jac[inside], wt, jac[inside])
            rhs = np.einsum("nci,nc,nc->ni", jac[inside], wt, r[inside])
            e = np.linalg.solve(lhs, rhs[..., None])[..., 0]
            rx, ry = np.sqrt(np.mean(e[:, 0] ** 2)), np.sqrt(np.mean(e[:, 1] ** 2))
            print(
                f"  {name:16s} {rx / bx:.2f} / {ry / by:.2f} x the bound, "
                f"max {1e3 * np.abs(e[:, 0]).max():.1f} / {1e3 * np.abs(e[:, 1]).max():.1f} um"
            )


if __name__ == "__main__":
    main()
