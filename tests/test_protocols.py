"""Protocol definitions match the paper / LOTUS and the installed LIBERO task order."""

import pytest

from featurestore.errors import InputError
from train.protocols import PROTOCOLS, get_protocol, task_name


def test_ten_task_suites_split_six_base_four_stages():
    for name in ("libero_object", "libero_goal"):
        proto = get_protocol(name)
        assert [t.index for t in proto.base] == [0, 1, 2, 3, 4, 5]
        assert [[t.index for t in s] for s in proto.stages] == [[6], [7], [8], [9]]


def test_libero50_has_25_base_and_5_stages_of_5_disjoint_kitchen_tasks():
    proto = PROTOCOLS["libero_50"]
    assert len(proto.base) == 25 and [len(s) for s in proto.stages] == [5] * 5
    all_tasks = set(proto.base) | set(proto.lifelong)
    assert len(all_tasks) == 50
    names = [task_name(t) for t in sorted(all_tasks, key=lambda t: (t.suite, t.index))]
    assert all(n.startswith("KITCHEN_SCENE") for n in names)


def test_lotus_lifelong_task_names():
    obj = [task_name(t) for t in PROTOCOLS["libero_object"].lifelong]
    assert [n.split("_")[3] for n in obj] == ["butter", "milk", "chocolate", "orange"]
    goal = [task_name(t) for t in PROTOCOLS["libero_goal"].lifelong]
    assert goal == [
        "put_the_cream_cheese_in_the_bowl",
        "turn_on_the_stove",
        "put_the_bowl_on_the_plate",
        "put_the_wine_bottle_on_the_rack",
    ]


def test_unknown_protocol_is_named_in_error():
    with pytest.raises(InputError, match="--suite"):
        get_protocol("libero_spatial_typo")
