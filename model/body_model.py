"""The body model every stage uses: SMPL layout through ``smplx``, free Anny-built default or real SMPL files.

``BodyModel.forward`` takes SMPL-layout parameters and returns vertices and joints; ``scale`` is a uniform
factor about the origin applied before ``transl`` (the scan's frame may differ in size from the model's).
"""

from __future__ import annotations

import _compat_pickle
import contextlib
import io
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import smplx
import torch
from smplx.utils import Struct

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_BODY_MODEL = ASSETS / "anny_smpl.npz"
BODY_MODEL_ENV = "NFICP_BODY_MODEL"  # the service's setting (jobstore.settings.Settings.body_model)
NUM_BODY_POSE = 69


@dataclass
class BodyOutput:
    vertices: torch.Tensor  # (B, V, 3)
    joints: torch.Tensor  # (B, 24, 3)


class _ChumpyStandIn:
    """Unpickles the chumpy arrays inside original SMPL files without chumpy (which breaks on numpy 2)."""

    def __init__(self, *args, **kwargs):
        self.x = None

    def __setstate__(self, state):
        self.x = np.asarray(state.get("x")) if isinstance(state, dict) else None


# The only globals an SMPL-format pickle needs (Python 2 names are mapped to Python 3 ones first): numpy
# arrays, dtypes and scalars (``numpy.core`` before numpy 2, ``numpy._core`` since), the helpers pickle
# itself uses to rebuild objects and bytes, scipy sparse matrices (checked by type below) and chumpy arrays
# (read by ``_ChumpyStandIn``). Anything else (``os.system``, ``builtins.eval``...) is refused: a pickle
# naming it could run code.
_SAFE_GLOBALS = {("copyreg", "_reconstructor"), ("builtins", "object"), ("_codecs", "encode"),
                 ("numpy", "ndarray"), ("numpy", "dtype")} | {
    (core + suffix, name) for core in ("numpy.core", "numpy._core")
    for suffix, name in ((".multiarray", "_reconstruct"), (".multiarray", "scalar"), (".numeric", "_frombuffer"))}


class UnsafePickle(pickle.UnpicklingError):
    """A model pickle names a global that SMPL files never hold."""


class _SmplUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return _ChumpyStandIn
        py3 = _compat_pickle.NAME_MAPPING.get((module, name))
        py3 = py3 or (_compat_pickle.IMPORT_MAPPING.get(module, module), name)
        if py3 in _SAFE_GLOBALS:
            return super().find_class(module, name)
        if py3[0] == "scipy.sparse" or py3[0].startswith("scipy.sparse."):
            import scipy.sparse as sp

            found = super().find_class(module, name)
            if isinstance(found, type) and issubclass(found, (sp.spmatrix, sp.sparray)):
                return found
        raise UnsafePickle(f"refusing to load {py3[0]}.{py3[1]} from a body-model pickle: SMPL files hold only "
                           "numpy arrays, scipy sparse matrices and chumpy arrays")


def _plain(value):
    if isinstance(value, _ChumpyStandIn):
        return value.x
    if hasattr(value, "todense"):  # scipy sparse J_regressor in original SMPL files
        return np.asarray(value.todense())
    return value


def read_smpl_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an SMPL-format model from a ``.pkl`` (original SMPL layout) or ``.npz`` file."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    else:
        with open(path, "rb") as fh:
            try:
                loaded = _SmplUnpickler(fh, encoding="latin1").load()
            except UnsafePickle as e:
                raise UnsafePickle(f"{path}: {e}") from None
        if not isinstance(loaded, dict):
            raise ValueError(f"{path} is not an SMPL-format model: a pickle of {type(loaded).__name__}")
        arrays = {k: _plain(v) for k, v in loaded.items()}
    missing = {"v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f"} - set(arrays)
    if missing:
        raise ValueError(f"{path} is not an SMPL-format model: missing {sorted(missing)}")
    if "posedirs" not in arrays or arrays["posedirs"] is None:
        v_count = arrays["v_template"].shape[0]
        arrays["posedirs"] = np.zeros((v_count, 3, 9 * (arrays["weights"].shape[1] - 1)), np.float32)
    return arrays


class BodyModel(torch.nn.Module):
    """An SMPL-layout body model (24 joints) loaded by ``smplx`` from SMPL-format arrays.

    Attributes: ``name`` ("anny-smpl" or "smpl"), ``source`` (the file it came from), ``num_betas``,
    ``faces`` (F, 3) int64 numpy array, ``num_vertices``, ``parents`` (24,).
    """

    def __init__(self, arrays: dict[str, np.ndarray], name: str, source: str, num_betas: int = 10):
        super().__init__()
        struct = Struct(**{k: v for k, v in arrays.items() if k in (
            "v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")})
        # smplx prints a warning about 10 shape coefficients to stdout, which would corrupt `--json` output.
        with contextlib.redirect_stdout(io.StringIO()):
            self.smpl = smplx.SMPL(model_path=None, data_struct=struct, num_betas=num_betas,
                                   create_betas=False, create_body_pose=False, create_global_orient=False,
                                   create_transl=False)
        self.name, self.source = name, source
        self.num_betas = self.smpl.num_betas
        self.faces = np.asarray(arrays["f"], dtype=np.int64)
        self.num_vertices = int(np.asarray(arrays["v_template"]).shape[0])
        self.parents = self.smpl.parents

    def forward(self, betas: torch.Tensor, body_pose: torch.Tensor, global_orient: torch.Tensor,
                transl: torch.Tensor | None = None, scale: torch.Tensor | None = None) -> BodyOutput:
        """betas (B, num_betas), body_pose (B, 69), global_orient (B, 3), transl (B, 3), scale (B, 1)."""
        out = self.smpl(betas=betas, body_pose=body_pose, global_orient=global_orient, return_verts=True)
        verts, joints = out.vertices, out.joints[:, :24]
        if scale is not None:
            verts, joints = verts * scale[:, None], joints * scale[:, None]
        if transl is not None:
            verts, joints = verts + transl[:, None], joints + transl[:, None]
        return BodyOutput(vertices=verts, joints=joints)

    def zero_params(self, batch: int = 1, device=None) -> dict[str, torch.Tensor]:
        """Rest pose, mean shape, unit scale."""
        device = device or self.smpl.v_template.device
        return {
            "betas": torch.zeros(batch, self.num_betas, device=device),
            "body_pose": torch.zeros(batch, NUM_BODY_POSE, device=device),
            "global_orient": torch.zeros(batch, 3, device=device),
            "transl": torch.zeros(batch, 3, device=device),
            "scale": torch.ones(batch, 1, device=device),
        }

    @property
    def v_template(self) -> torch.Tensor:
        return self.smpl.v_template


def body_model_path(path: str | Path | None = None) -> Path | None:
    """The SMPL-format file results are to be given in: ``path``, else ``NFICP_BODY_MODEL``, else None (the
    shipped model). A named file that does not exist is an error here, not at the first job."""
    chosen = path or os.environ.get(BODY_MODEL_ENV, "").strip() or None
    if chosen is None:
        return None
    if not Path(chosen).is_file():
        raise FileNotFoundError(f"body model {chosen} not found (--body-model / {BODY_MODEL_ENV})")
    return Path(chosen)


def load_body_model(path: str | Path | None = None) -> BodyModel:
    """The shipped Anny-built model, or the SMPL-format model at ``path`` (``.pkl`` or ``.npz``)."""
    if path is None:
        if not DEFAULT_BODY_MODEL.exists():
            raise FileNotFoundError(
                f"{DEFAULT_BODY_MODEL} is missing: run `nficp build-body-model` to build it from Anny")
        return BodyModel(read_smpl_arrays(DEFAULT_BODY_MODEL), name="anny-smpl", source=DEFAULT_BODY_MODEL.name)
    path = Path(path)
    return BodyModel(read_smpl_arrays(path), name="smpl", source=str(path))
