"""ER's raw-frame loader reads exactly the stored frames, in the order asked, and names a missing file."""

import numpy as np
import pytest

from featurestore.errors import InputError
from pipeline.demos import find_demo_files, open_demo_file
from pipeline.raw_frames import OBS_KEYS, HDF5FrameLoader


@pytest.mark.sim
def test_frames_match_demo_arrays_in_requested_order(tiny_demo_dir):
    path = next(iter(find_demo_files(tiny_demo_dir, "libero_object").values()))
    demo = open_demo_file(path).demo("demo_0")
    t = np.array([5, 0, 0, 3, len(demo) - 1])
    loader = HDF5FrameLoader()
    frames = loader(str(path), "demo_0", t)
    for key in OBS_KEYS:
        np.testing.assert_array_equal(frames[key], demo.obs[key][t])
    loader.close()


@pytest.mark.sim
def test_relocated_file_is_found_under_data_dir(tiny_demo_dir):
    path = next(iter(find_demo_files(tiny_demo_dir, "libero_object").values()))
    loader = HDF5FrameLoader(tiny_demo_dir)
    frames = loader(f"/elsewhere/{path.name}", "demo_1", np.array([1]))
    assert frames["agentview_rgb"].shape == (1, 128, 128, 3)
    with pytest.raises(InputError, match="not found"):
        HDF5FrameLoader()(f"/elsewhere/{path.name}", "demo_1", np.array([1]))
