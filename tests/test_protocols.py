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


def test_restricted_protocol_drops_left_out_tasks_and_the_stages_they_empty():
    goal = get_protocol("libero_goal")
    keep = [t for t in goal.base + goal.lifelong if t.index in (1, 2, 4, 6, 8, 9)]
    part = goal.restricted(keep)
    assert [t.index for t in part.base] == [1, 2, 4]
    assert [[t.index for t in s] for s in part.stages] == [[6], [8], [9]]
    assert part.name == "libero_goal" and goal.restricted(goal.base + goal.lifelong) == goal
    with pytest.raises(InputError, match="no lifelong task left"):
        goal.restricted(goal.base)


def test_restricted_by_name_names_the_unknown_task():
    goal = get_protocol("libero_goal")
    named = goal.restricted_by_name([task_name(goal.base[0]), "turn_on_the_stove"])
    assert [task_name(t) for t in named.lifelong] == ["turn_on_the_stove"]
    with pytest.raises(InputError, match=r"--tasks: \['turn_on_the_oven'\] are not tasks of libero_goal"):
        goal.restricted_by_name(["turn_on_the_oven"])


def test_demo_counts_are_the_papers_and_survive_restriction():
    from train.protocols import DemoCounts

    for proto in PROTOCOLS.values():
        assert proto.demos == DemoCounts(base=None, lifelong=10)  # every base demo, 10 per lifelong task
        assert proto.restricted(proto.base + proto.lifelong[:1]).demos == proto.demos
    with pytest.raises(InputError, match="--demos-base must be >= 1"):
        DemoCounts(base=0)
