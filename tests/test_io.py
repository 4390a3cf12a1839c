"""Atomic writes: an interrupted write leaves the previous file whole and no temporary behind."""

from __future__ import annotations

import numpy as np
import pytest

from patchwrap.data.io import atomic_write, colorize_depth, inverse_depth_range, write_json, write_npy


def test_interrupted_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "result.json"
    write_json(target, {"ok": 1})

    def broken(tmp):
        with open(tmp, "w") as fh:
            fh.write('{"half": ')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, broken)
    assert target.read_text().strip().startswith('{\n  "ok": 1')
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_write_npy_round_trip(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_npy(tmp_path / "sub" / "a.npy", a)
    assert np.array_equal(np.load(tmp_path / "sub" / "a.npy"), a)


def test_colorize_depth_black_where_invalid():
    depth = np.linspace(1, 50, 200, dtype=np.float32).reshape(10, 20)
    valid = depth < 30
    rgb = colorize_depth(depth, valid)
    assert rgb.shape == (10, 20, 3) and rgb.dtype == np.uint8
    assert (rgb[~valid] == 0).all() and rgb[valid].max() > 0


def test_colorize_depth_on_a_shared_scale():
    depth = np.linspace(1, 50, 200, dtype=np.float32).reshape(10, 20)
    valid = np.ones_like(depth, bool)
    scale = inverse_depth_range(depth, valid)
    assert np.array_equal(colorize_depth(depth, valid, inv_range=scale), colorize_depth(depth, valid))
    near = depth.copy()
    near[:5] = 1.0  # another map: on its own scale its colours shift, on the shared scale its far half keeps them
    shared = colorize_depth(near, valid, inv_range=scale)
    assert np.array_equal(shared[5:], colorize_depth(depth, valid)[5:])
    assert not np.array_equal(colorize_depth(near, valid)[5:], shared[5:])
    assert (colorize_depth(np.full_like(depth, 0.5), valid, inv_range=(1 / 50, 1.0)) == shared[0, 0]).all()  # clipped
    assert inverse_depth_range(depth, np.zeros_like(valid)) is None


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_files_get_the_mode_open_would_give(tmp_path, umask):
    import os
    import stat

    from patchwrap.data.io import write_depth_png

    old = os.umask(umask)
    try:
        paths = [write_json(tmp_path / "a.json", {"x": 1}), write_npy(tmp_path / "a.npy", np.zeros(3)),
                 tmp_path / "d.png"]
        write_depth_png(paths[2], np.ones((4, 5), np.float32))
        with open(tmp_path / "plain.txt", "w"):
            pass
    finally:
        os.umask(old)
    expected = stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode)
    assert expected == 0o666 & ~umask
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == expected, p
