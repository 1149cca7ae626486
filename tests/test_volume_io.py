"""Save and load are an exact round trip; writes are atomic."""

import numpy as np
import pytest

from addon.engine import LightVolume, Settings, bake
from lpv_testing import random_scene


def test_round_trip_is_exact(tmp_path):
    scene, bounds = random_scene(1)
    vol = bake(scene, Settings(resolution=10, bounds=bounds, iterations=4, rsm_size=128, backend="cpu"))
    path = tmp_path / "volume.lpv"  # any name: no extension is added
    vol.save(path)
    back = LightVolume.load(path)
    assert back.grid == vol.grid
    assert back.intensity_sh.dtype == np.float32
    np.testing.assert_array_equal(back.intensity_sh, vol.intensity_sh)
    assert back.stats == vol.stats
    assert sorted(p.name for p in tmp_path.iterdir()) == ["volume.lpv"]  # no temporary left


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    scene, bounds = random_scene(1)
    vol = bake(scene, Settings(resolution=6, bounds=bounds, iterations=1, rsm_size=64, backend="cpu"))
    import addon.engine.volume as volume_module

    def fail(*_args, **_kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(volume_module.os, "replace", fail)
    with pytest.raises(OSError):
        vol.save(tmp_path / "v.npz")
    assert list(tmp_path.iterdir()) == []


def test_shape_is_checked():
    scene, bounds = random_scene(1)
    vol = bake(scene, Settings(resolution=6, bounds=bounds, iterations=0, rsm_size=64, backend="cpu"))
    with pytest.raises(ValueError):
        LightVolume(vol.grid, vol.intensity_sh[:, :, :-1])
