"""write_mat on long strided columns: the bytes scipy.io.savemat writes."""

import numpy as np
from scipy.io import loadmat, savemat

from pmsg_nmpc.io.result_files import write_mat


def test_long_strided_columns_are_what_savemat_writes(tmp_path):
    """Columns of a row-major table (strided views, as a run's are), longer than the
    writer's copy buffer and not a multiple of it, a reversed view and a contiguous one."""
    rng = np.random.default_rng(5)
    table = rng.normal(size=(150_001, 4))
    variables = {
        "a": table[:, 0],
        "b": table[:, 3],
        "reversed": table[::-1, 1],
        "contiguous": np.ascontiguousarray(table[:, 2]),
        "run_json": '{"x": 1}',
    }
    write_mat(tmp_path / "ours.mat", variables)
    savemat(tmp_path / "scipy.mat", variables, do_compression=False)
    ours, theirs = (tmp_path / "ours.mat").read_bytes(), (tmp_path / "scipy.mat").read_bytes()
    assert len(ours) == len(theirs) and ours[116:] == theirs[116:]
    mat = loadmat(tmp_path / "ours.mat")
    assert np.array_equal(mat["reversed"][0], table[::-1, 1])
