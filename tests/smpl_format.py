"""A synthetic SMPL-format model file with another topology than the shipped model, for the real-SMPL path.

The shipped model's vertices are merged on an 8 mm grid (7,066 vertices, more than the 6,890 smplx's extra
joints index), every array averaged over the merged vertices (blend shapes, skinning weights), the joint
regressor carried over, the faces renumbered; the body is then made 5% smaller. Written as the original SMPL
pickles are (chumpy arrays, scipy-sparse J_regressor), by tests/test_body_model.py's writer.
"""

import numpy as np
import scipy.sparse as sp

from model.body_model import DEFAULT_BODY_MODEL, read_smpl_arrays
from test_body_model import _write_fake_smpl_pkl


def merged_model_arrays(cell: float = 0.008, size: float = 0.95) -> dict[str, np.ndarray]:
    arrays = read_smpl_arrays(DEFAULT_BODY_MODEL)
    v = arrays["v_template"].astype(np.float64)
    _, cluster = np.unique(np.floor(v / cell).astype(np.int64), axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    n, c = len(v), int(cluster.max()) + 1
    assign = sp.csr_matrix((np.ones(n), (np.arange(n), cluster)), shape=(n, c))
    mean = sp.diags(1.0 / np.asarray(assign.sum(0)).ravel()) @ assign.T

    def avg(a):
        return (mean @ np.asarray(a, np.float64).reshape(n, -1)).reshape((c,) + np.shape(a)[1:])

    faces = cluster[arrays["f"]]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    _, first = np.unique(np.sort(faces, 1), axis=0, return_index=True)
    return {"v_template": avg(v) * size, "shapedirs": avg(arrays["shapedirs"]) * size,
            "posedirs": avg(arrays["posedirs"]), "weights": avg(arrays["weights"]),
            "J_regressor": np.asarray(sp.csr_matrix(arrays["J_regressor"]) @ assign.toarray()),
            "kintree_table": arrays["kintree_table"], "f": faces[np.sort(first)]}


def write_smpl_format_model(path) -> dict[str, np.ndarray]:
    arrays = merged_model_arrays()
    _write_fake_smpl_pkl(path, arrays)
    return arrays


def write_t_pose_smpl_format_model(path, abduction: float) -> dict[str, np.ndarray]:
    """The same model with its rest pose in a T pose, as real SMPL's is: the arrays of
    ``merged_model_arrays`` with ``v_template`` replaced by that model posed with both shoulders raised by
    ``abduction`` (radians, about z). Returns the arrays written (``v_template`` the T pose)."""
    import torch

    from model.body_model import load_body_model
    from model.body_transfer import LEFT_SHOULDER_Z, RIGHT_SHOULDER_Z

    arrays = merged_model_arrays()
    _write_fake_smpl_pkl(path, arrays)
    rest = load_body_model(path)
    params = rest.zero_params(1)
    params["body_pose"][0, LEFT_SHOULDER_Z], params["body_pose"][0, RIGHT_SHOULDER_Z] = abduction, -abduction
    with torch.no_grad():
        posed = rest(**params).vertices[0].numpy().astype(np.float64)
    arrays = dict(arrays, v_template=posed)
    _write_fake_smpl_pkl(path, arrays)
    return arrays
