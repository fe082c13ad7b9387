"""Layouts computed once: the subdivision topology, shared UVs and texel tables from the disk cache
are the arrays a fresh computation gives; a corrupt or unwritable cache changes nothing."""

from __future__ import annotations

import os

import numpy as np
import pytest

from facereg.registration import load_base, subdivide
from facereg.registration import layout_cache
from facereg.registration.subdivide import _build_topology, _subdivide_cached
from facereg.registration.texture import _build_raster, _shared_uv, _uv_raster, shared_uv


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """A fresh cache folder, and nothing remembered in memory."""
    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    layout_cache.clear_memory()
    _subdivide_cached.cache_clear()
    yield tmp_path / "cache" / "layouts"
    layout_cache.clear_memory()
    _subdivide_cached.cache_clear()


def _forget():
    layout_cache.clear_memory()
    _subdivide_cached.cache_clear()


def _fresh_topology(base, levels):
    return _build_topology(np.ascontiguousarray(base.triangles).tobytes(), base.point_count, levels, base.name)


def _assert_same_topology(a, b):
    for name, value in a.arrays().items():
        assert np.array_equal(value, b.arrays()[name]), name


def test_topology_from_disk_is_the_fresh_topology(empty_cache):
    base = load_base("ibug68")
    first = subdivide(base, 3)
    assert len(list(empty_cache.glob("topology-*.npz"))) == 1
    _forget()
    from_disk = subdivide(base, 3)
    _assert_same_topology(from_disk, _fresh_topology(base, 3))
    _assert_same_topology(from_disk, first)
    assert not from_disk.faces.flags.writeable


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong_arrays", "wrong_shape"])
def test_corrupt_topology_entry_is_rebuilt_silently(empty_cache, damage):
    base = load_base("facereg48")
    subdivide(base, 2)
    (entry,) = empty_cache.glob("topology-*.npz")
    if damage == "truncate":
        entry.write_bytes(entry.read_bytes()[:100])
    elif damage == "garbage":
        entry.write_bytes(b"not a zip file at all")
    elif damage == "wrong_arrays":
        np.savez(entry, faces=np.zeros((3, 3), np.int64))
    else:
        with np.load(entry) as data:
            arrays = dict(data)
        arrays["faces"] = arrays["faces"][:-1]
        with open(entry, "wb") as stream:
            np.savez(stream, **arrays)
    _forget()
    _assert_same_topology(subdivide(base, 2), _fresh_topology(base, 2))
    _forget()
    # ... and the rebuilt entry was written back, readable.
    assert layout_cache._read(entry, tuple(_fresh_topology(base, 2).arrays())) is not None


def test_unwritable_cache_folder_still_gives_the_topology(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("FACEREG_CACHE", str(blocker))
    _forget()
    try:
        _assert_same_topology(subdivide("ibug68", 2), _fresh_topology(load_base("ibug68"), 2))
    finally:
        _forget()


def test_keys_depend_on_inputs_and_version(monkeypatch):
    a = layout_cache.layout_key("topology", np.arange(6), 3)
    assert a == layout_cache.layout_key("topology", np.arange(6), 3)
    assert a != layout_cache.layout_key("topology", np.arange(6), 4)
    assert a != layout_cache.layout_key("topology", np.arange(6).astype(np.int32), 3)
    assert a != layout_cache.layout_key("uv", np.arange(6), 3)
    monkeypatch.setattr(layout_cache, "LAYOUT_CACHE_VERSION", layout_cache.LAYOUT_CACHE_VERSION + 1)
    assert a != layout_cache.layout_key("topology", np.arange(6), 3)


def test_uv_and_texel_tables_from_disk_are_the_fresh_ones(empty_cache):
    base = load_base("ibug68")
    topology = subdivide(base, 2)
    uv = shared_uv(base, topology)
    tables = _uv_raster(uv, topology.faces, 128)
    _forget()
    uv_disk = shared_uv(base, topology)
    assert np.array_equal(uv_disk, _shared_uv(base, topology))
    fresh = _build_raster(uv, topology.faces, 128)
    covered, face_index, bary, fill = _uv_raster(uv_disk, topology.faces, 128)
    assert np.array_equal(covered, fresh["covered"]) and np.array_equal(face_index, fresh["face_index"])
    assert np.array_equal(bary, fresh["barycentric"].astype(np.float64)) and np.array_equal(fill, fresh["fill"])
    assert all(np.array_equal(x, y) for x, y in zip(tables, (covered, face_index, bary, fill)))
    # The fill table points every texel at a covered one (uncovered texels take a neighbour's colour).
    assert covered.ravel()[fill].all()
    assert {p.name.split("-")[0] for p in empty_cache.glob("*.npz")} == {"topology", "uv", "texels"}
    assert all(os.stat(p).st_mode & 0o044 for p in empty_cache.glob("*.npz"))


@pytest.mark.parametrize("compressed", [False, True])
def test_entry_read_back_whatever_its_zip_storage(tmp_path, compressed):
    arrays = {"faces": np.arange(12, dtype=np.int64).reshape(4, 3), "weights": np.asfortranarray(np.ones((3, 2))),
              "name": np.str_("ibug68"), "levels": np.int64(4), "empty": np.zeros((0, 3), np.float32)}
    path = tmp_path / "entry.npz"
    (np.savez_compressed if compressed else np.savez)(path, **arrays)
    read = layout_cache._read(path, tuple(arrays))
    assert read is not None and set(read) == set(arrays)
    for name, value in arrays.items():
        assert read[name].dtype == np.asarray(value).dtype and np.array_equal(read[name], value), name
    if not compressed:   # mapped from the file, not copied: read-only views
        assert not read["faces"].flags.writeable and read["faces"].base is not None
    assert layout_cache._read(path, ("faces",)) is None   # other names: not this entry


def test_entry_read_without_mmap(tmp_path, monkeypatch):
    arrays = {"faces": np.arange(12, dtype=np.int64).reshape(4, 3)}
    np.savez(tmp_path / "entry.npz", **arrays)

    def no_mmap(*args, **kwargs):
        raise OSError("mmap not supported here")

    monkeypatch.setattr(layout_cache.mmap, "mmap", no_mmap)
    read = layout_cache._read(tmp_path / "entry.npz", ("faces",))
    assert read is not None and np.array_equal(read["faces"], arrays["faces"])
