"""Controller archives: numpy-readable, digest-checked and byte-reproducible."""

import zipfile

import numpy as np

from abstraction.integrity import array_digests, save_archive


def test_archive_is_the_same_bytes_whenever_it_is_written_and_numpy_reads_it(tmp_path, monkeypatch, rng):
    """Two saves of the same arrays an hour apart are byte-identical (members carry zip's epoch as
    their time, not the clock), and ``np.load`` returns the arrays and the recorded digests."""
    import time

    arrays = {"choice": rng.integers(0, 7, (300, 4), dtype=np.int16), "winning": rng.random(300) < 0.5}
    clock = [time.time()]
    monkeypatch.setattr(zipfile.time, "time", lambda: clock[0])
    a = save_archive(tmp_path / "a", {"name": "r0"}, arrays)
    clock[0] += 3600.0
    b = save_archive(tmp_path / "b.npz", {"name": "r0"}, arrays)
    assert a.name == "a.npz" and a.read_bytes() == b.read_bytes()
    with zipfile.ZipFile(a) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
    with np.load(a) as z:
        for k, v in arrays.items():
            assert np.array_equal(z[k], v) and z[k].dtype == v.dtype
        import json

        assert json.loads(str(z["meta"]))["arrays_sha256"] == array_digests(arrays)
