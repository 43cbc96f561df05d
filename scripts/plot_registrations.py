"""Look at registrations, not only at their numbers: one PNG of scans and registered bodies.

    /path/to/python-with-matplotlib scripts/plot_registrations.py runs/rv/clean --out runs/rv/clean.png
        [--shapes 10,21]

Reads the ``NAME.npz`` files ``scripts/realval_stages.py --keep DIR`` writes (``scan``, ``vertices``,
``fitted``) and draws, per shape, two orthogonal views (X-Y and Z-Y, +Y up): the scan in grey, the
registered body on top (coloured by each vertex's distance to the scan, 0-5 cm), and the fitted body
before refinement as an outline. Needs matplotlib (a development tool, not a dependency of the package).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir")
    ap.add_argument("--out", required=True)
    ap.add_argument("--shapes", default="")
    a = ap.parse_args()
    files = sorted(Path(a.dir).glob("*.npz"), key=lambda p: (len(p.stem), p.stem))
    if a.shapes:
        files = [f for f in files if f.stem in set(a.shapes.split(","))]
    cols = 4
    rows = (2 * len(files) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4.5 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for i, f in enumerate(files):
        z = np.load(f)
        scan, verts, fitted = z["scan"], z["vertices"], z["fitted"]
        dist = cKDTree(scan).query(verts)[0]
        for j, (h, name) in enumerate(((0, "front X-Y"), (2, "side Z-Y"))):
            ax = axes.ravel()[2 * i + j]
            ax.scatter(scan[::3, h], scan[::3, 1], s=0.3, c="0.75")
            ax.scatter(fitted[::7, h], fitted[::7, 1], s=0.2, c="tab:blue", alpha=0.3)
            ax.scatter(verts[::3, h], verts[::3, 1], s=0.3, c=np.clip(dist[::3], 0, 0.05), cmap="magma_r",
                       vmin=0, vmax=0.05)
            ax.set_aspect("equal")
            ax.set_title(f"{f.stem} {name}", fontsize=9)
    fig.tight_layout()
    fig.savefig(a.out, dpi=70)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
