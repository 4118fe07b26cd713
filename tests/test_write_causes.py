"""A failed write names the cause its system error says: permission, a read-only file system, a
file too large, a full disk or quota, an I/O error; never a full disk for the others."""

from __future__ import annotations

import errno

import pytest

import pbfcli.trajectory.layout as layout_module
from pbfcli.trajectory.writer import failure_cause
from tests.conftest import assert_one_line_error, small_scene_text

CAUSES = {
    errno.EACCES: "no permission", errno.EPERM: "no permission", errno.EROFS: "read-only",
    errno.EFBIG: "larger than the file system", errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "quota", errno.EIO: "I/O error",
}


@pytest.mark.parametrize("code", sorted(CAUSES), ids=lambda c: errno.errorcode[c])
def test_each_system_error_names_its_own_cause(code):
    as_oserror = failure_cause(OSError(code, "refused"))
    # as HDF5 reports it: the errno inside a text of many lines
    as_hdf5 = failure_cause(RuntimeError(
        f"Unable to synchronously open file (file write failed: time = now, errno = {code}, "
        f"error message = 'refused', ...)"))
    for cause in (as_oserror, as_hdf5):
        assert cause.startswith("likely cause: ") and CAUSES[code] in cause, cause
        if code not in (errno.ENOSPC, errno.EDQUOT):
            assert "full" not in cause, cause


def test_a_file_too_large_mid_run_is_not_blamed_on_the_disk(cli, tmp_path, monkeypatch):
    real_put = layout_module.put_rows

    def failing_put(dataset, start, rows):
        if dataset.name == "/VTKHDF/Steps/PointOffsets" and start == 2:
            raise OSError(errno.EFBIG, "File too large")
        return real_put(dataset, start, rows)

    monkeypatch.setattr(layout_module, "put_rows", failing_put)
    scene = tmp_path / "block.toml"
    scene.write_text(small_scene_text(steps=8))
    err = assert_one_line_error(cli("run", scene, "-o", tmp_path / "out.h5", "-q"),
                                "File too large", "larger than the file system", code=1)
    assert "disk is full" not in err
