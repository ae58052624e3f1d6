"""How `pipeline eval` spreads episodes when --workers / --batch are not given (eval.parallelism)."""

from __future__ import annotations

import pytest

from eval.parallelism import (
    ENV_GIB,
    LOCKSTEP,
    WORKER_GIB,
    Parallelism,
    available_gib,
    choose,
    idle_cores,
    usable_cores,
)


def test_one_worker_per_core_and_lockstep_where_each_has_the_episodes():
    spread = choose(lod="fast", episodes=40, env_cache=4, cores=2, memory_gib=20.0)
    assert (spread.workers, spread.batch, spread.chosen) == (2, LOCKSTEP, True)
    # 2 workers with 5 episodes each cannot keep 4 slots busy: one env at a time
    assert (choose(lod="fast", episodes=10, env_cache=4, cores=2, memory_gib=20.0).batch) == 1
    # never more workers than episodes
    assert choose(lod="fast", episodes=1, env_cache=4, cores=8, memory_gib=64.0).workers == 1


def test_given_values_are_kept_and_the_other_is_chosen_around_them():
    given = choose(lod="fast", episodes=40, env_cache=4, workers=3, batch=2, cores=2, memory_gib=1.0)
    assert given == Parallelism(
        3, 2, chosen=False, memory_gib=1.0
    )  # as told, even beyond the cores and memory
    spread = choose(lod="fast", episodes=40, env_cache=4, workers=1, cores=2, memory_gib=20.0)
    assert (spread.workers, spread.batch) == (1, LOCKSTEP)
    spread = choose(lod="fast", episodes=40, env_cache=4, batch=1, cores=2, memory_gib=20.0)
    assert (spread.workers, spread.batch) == (2, 1)


def test_short_memory_drops_slots_then_workers():
    env = ENV_GIB["fast"]
    # 4 workers x 4 slots x 4 cached envs do not fit; 4 workers with one slot each do
    spread = choose(
        lod="fast", episodes=80, env_cache=4, cores=4, memory_gib=4 * (WORKER_GIB + 4 * env) + 0.1
    )
    assert (spread.workers, spread.batch) == (4, 1)
    spread = choose(
        lod="fast", episodes=80, env_cache=4, cores=4, memory_gib=2 * (WORKER_GIB + 4 * env) + 0.1
    )
    assert (spread.workers, spread.batch) == (2, 1)
    # a full-LOD env weighs more: the same memory holds fewer slots
    memory = 2 * (WORKER_GIB + LOCKSTEP * 4 * env) + 0.1
    assert choose(lod="fast", episodes=80, env_cache=4, cores=2, memory_gib=memory).batch == LOCKSTEP
    assert choose(lod="full", episodes=80, env_cache=4, cores=2, memory_gib=memory).batch < LOCKSTEP


def test_given_values_beyond_the_memory_are_kept_with_a_warning(caplog):
    with caplog.at_level("WARNING"):
        spread = choose(lod="full", episodes=80, env_cache=4, workers=2, batch=4, memory_gib=4.0)
    assert (spread.workers, spread.batch) == (2, 4) and "--batch 4" in caplog.text


def test_the_machine_is_read(monkeypatch):
    assert usable_cores() >= 1 and available_gib() > 0
    monkeypatch.setattr("eval.parallelism.usable_cores", lambda: 2)
    monkeypatch.setattr("psutil.cpu_count", lambda: 2)
    for busy_percent, idle in ((55.0, 1), (100.0, 1), (5.0, 2)):  # another job holds a core; both; none
        monkeypatch.setattr("psutil.cpu_percent", lambda interval, p=busy_percent: p)
        assert idle_cores() == idle


@pytest.mark.parametrize("option", ["--workers", "--batch"])
def test_zero_is_refused_naming_the_option(option):
    from eval.plan import EvalConfig
    from featurestore.errors import InputError

    with pytest.raises(InputError, match=option):
        EvalConfig(**{option.strip("-"): 0})


def test_given_workers_leave_the_cores_uncounted(monkeypatch):
    def no_sample(*args, **kwargs):
        raise AssertionError("idle cores sampled although --workers was given")

    monkeypatch.setattr("eval.parallelism.idle_cores", no_sample)
    spread = choose(lod="fast", episodes=40, env_cache=4, workers=1, memory_gib=20.0)
    assert (spread.workers, spread.batch, spread.idle_cores, spread.memory_gib) == (1, LOCKSTEP, None, 20.0)
