"""Property: any bytes given to a reader give a parsed result or a FaceRegError, never another exception.

Each case mutates a valid file (flips, inserts, deletes, truncations, splices, numbers replaced by
nan/inf/1e30/-1/2**31...: tests/io/reader_fuzzing.py) and calls the entry point a user's file goes
through (load_mesh, read_glb_morphs, read_landmarks_on, describe_fap_file, read_fdp, read_image).
Warnings count as failures (pytest turns them into errors). The hypothesis deadline bounds the
time of one call. tools/fuzz_readers.py runs the same cases 10,000 times each under a memory limit.
"""

from __future__ import annotations

import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import reader_fuzzing
from facereg.errors import FaceRegError

MESH_CASES = ["obj", "obj_colours", "ply_ascii", "ply_binary", "stl_binary", "stl_ascii", "glb_static",
              "glb_morph", "png_texture"]
LANDMARK_CASES = ["landmarks_json", "landmarks_pp", "landmarks_ljson"]
FAP_CASES = ["fap_greta", "fap_vreng", "fap_xface", "fdp_xface"]
#: Examples per case: ~16 cases x 120 keep this module near 30 s on the shared 2-core machine.
EXAMPLES = 120


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    # the .fap seeds from ../shared or the fetched copies (facereg.paths.find_data)
    return reader_fuzzing.make_seeds(tmp_path_factory.mktemp("seeds"), shared=None)


@pytest.mark.parametrize("case", MESH_CASES + LANDMARK_CASES + FAP_CASES)
def test_mutated_file_gives_a_result_or_a_facereg_error(case, seeds, tmp_path):
    if case not in seeds:
        from facereg.paths import missing_data_hint

        pytest.skip(missing_data_hint("fap-samples"))
    seed = seeds[case]
    folder = tmp_path / case
    shutil.copytree(seed.parent, folder)
    target = folder / seed.name
    original = seed.read_bytes()
    read = reader_fuzzing.reader_for(case)
    read(target)                       # the unmutated seed is a valid file

    @settings(max_examples=EXAMPLES, deadline=2000, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(st.data())
    def check(data):
        mutated = reader_fuzzing.mutate(original, lambda low, high: data.draw(st.integers(low, high)))
        target.write_bytes(mutated)
        try:
            read(target)
        except FaceRegError as exc:
            message = str(exc)
            assert message.startswith(f"{target}: ") and "\n" not in message, message

    check()
