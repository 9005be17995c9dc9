"""bench/plant_tick.py drives a real PlantNode through its realtime tick (the wake-up and six
COMMAND handlers): every command taken on its fast path, the physics floor timed within the
tick. Behaviour only, never timing (the VM stalls)."""

from bench.plant_tick import active_plant, commands, measure


def test_the_benchmark_takes_every_command_and_times_the_physics_inside_the_tick():
    tick, wake, steps = measure(0.002, ticks=30, rounds=1, gap=False)  # (it asserts the counts)
    assert 0 < steps < wake <= tick


def test_its_commands_are_the_plants_current_tick_and_taken_on_the_fast_path():
    node = active_plant(0.002, 10, hub="test-plant-tick-bench")
    try:
        node.on_timeout()  # sample 0 out

        def general_path(*args: object) -> bool:
            raise AssertionError("a current, sound command went the general way")

        node.intake.take = general_path  # type: ignore[method-assign]
        for key, payload in commands(node, 0, 0.002):
            node.handle(key, payload, 0)
        assert node.intake.got == [True] * 6 and node.counters["commands"] == 6
        assert node.counters["stale_commands"] == node.counters["corrupt_commands"] == 0
    finally:
        node.close()
