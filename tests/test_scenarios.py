"""Scenario splits: disjoint seed ranges, training resets only in train, the route-type classifier on
hand-built routes, and the stratified validation and test splits."""

import collections
import json

import numpy as np
import pytest

from jax_interp_drive import actors, evaluation, training
from jax_interp_drive.envs import scenarios, town as town_lib, urban
from tiny import tiny_config

TOWN = town_lib.build_town(3, 150.0, True)


def test_split_ranges_are_disjoint_and_name_their_seeds():
    ranges = sorted(scenarios.RANGES.values())
    assert all(stop <= start for (_, stop), (start, _) in zip(ranges, ranges[1:]))
    assert set(scenarios.RANGES) == set(scenarios.SPLITS)
    for name, (start, stop) in scenarios.RANGES.items():
        assert scenarios.split_of(start) == scenarios.split_of(stop - 1) == name
    with pytest.raises(ValueError, match="lies in no split's range"):
        scenarios.split_of(0)
    with pytest.raises(ValueError, match="lies in no split's range"):
        scenarios.split_of(2_000_000)                      # the retired first test draw
    with pytest.raises(ValueError, match="lies in no split's range"):
        scenarios.split_of(2_500_000)                      # the retired second test draw
    assert scenarios.RANGES["train"][1] <= 2**31           # a checkpoint stores seeds as int32


def test_no_training_seed_is_a_validation_or_test_seed():
    seeds = np.array([scenarios.train_seed(stream, episode)
                      for stream in [(s,) for s in range(50)] + [(s, 3, a, 0, 1) for s in range(5) for a in range(4)]
                      for episode in range(200)])
    start, stop = scenarios.RANGES["train"]
    assert seeds.min() >= start and seeds.max() < stop
    assert len(np.unique(seeds)) == len(seeds)             # distinct streams, distinct scenarios
    assert scenarios.train_seed((1,), 0) == scenarios.train_seed((1,), 0) != scenarios.train_seed((1,), 1)
    with pytest.raises(ValueError, match="non-negative"):
        scenarios.train_seed((-1,), 0)


def test_the_trainers_and_actors_resets_draw_train_seeds(tmp_path):
    config = tiny_config(tmp_path)
    config.seed = 1                    # its first reset was once evaluation scenario 1_000_003
    config.agent = "sac_state"         # the cheapest agent to build: seeding is the loop's
    trainer = training.Trainer(config)
    begun = []
    while len(begun) < 2:                                   # two episodes begin
        trainer.collect_step()
        seed = trainer.collector.stepper.env.state_dict()["seed"]
        if not begun or begun[-1] != seed:
            begun.append(seed)
    assert begun == [scenarios.train_seed((1,), k) for k in range(2)]
    assert {scenarios.split_of(seed) for seed in begun} == {"train"}
    actor = actors.EnvActor(trainer.algo, config, 2, (0, 1), 0)
    assert actor.train_stream == (1, 3, 2, 0, 1)


def test_training_refuses_to_evaluate_on_test(tmp_path):
    config = tiny_config(tmp_path)
    config.eval.split = "test"
    with pytest.raises(ValueError, match="eval.split must be 'validation' while training"):
        training.validate_config(config)
    del config.eval["split"]           # a run saved before the splits existed is not resumed
    with pytest.raises(ValueError, match="eval.split must be 'validation' while training.*got None"):
        training.validate_config(config)


@pytest.mark.parametrize("lanes, moves, kind", [
    ([("J0_0:out3", "J1_0:in1", 0), ("J1_0:in1", "J1_0:out3", 0), ("J1_0:out3", "J2_0:in1", 0)],
     ["straight"], "straight"),
    ([("J0_2:out3", "J1_2:in1", 0), ("J1_2:in1", "J1_2:out0", 0), ("J1_2:out0", "J1_2:snk0", 0)],
     ["right"], "right"),                                   # eastbound, then south (+y) on screen
    ([("J0_0:out3", "J1_0:in1", 0), ("J1_0:in1", "J1_0:out2", 0), ("J1_0:out2", "J1_0:snk2", 0)],
     ["left"], "left"),                                     # eastbound, then north (-y)
    ([("J0_1:out3", "J1_1:in1", 0), ("J1_1:in1", "J1_1:re1", 0), ("J1_1:re1", "J1_1:rx0", 0),
      ("J1_1:rx0", "J1_1:re0", 0), ("J1_1:re0", "J1_1:rx3", 0), ("J1_1:rx3", "J1_1:out3", 0),
      ("J1_1:out3", "J2_1:in1", 0), ("J2_1:in1", "J2_1:out3", 0)],
     ["roundabout", "straight"], "roundabout"),
    ([("J0_0:src1", "J0_0:in1", 0), ("J0_0:in1", "J0_0:out0", 0), ("J0_0:out0", "J0_1:in2", 0),
      ("J0_1:in2", "J0_1:out3", 0)],
     ["right", "left"], "several"),                         # south, then east: a left turn
    ([("J0_2:out3", "J1_2:in1", 0), ("J1_2:in1", "J1_2:out2", 0), ("J1_2:out2", "J1_1:in0", 0),
      ("J1_1:in0", "J1_1:re0", 0)],
     ["left", "roundabout"], "several"),
    ([("J0_0:out3", "J1_0:in1", 0)], [], "straight"),      # no junction passed
])
def test_route_type_of_hand_built_routes(lanes, moves, kind):
    for lane in lanes:
        TOWN.network.get_lane(lane)                         # every lane exists
    assert scenarios.junction_moves(lanes, TOWN) == moves
    assert scenarios.route_type(lanes, TOWN) == kind


def test_test_and_validation_splits_are_stratified_by_route_type():
    config = urban.default_config()
    test = scenarios.split_scenarios("test", scenarios.SIZES["test"], config)
    counts = collections.Counter(kind for _, kind in test)
    assert len(test) >= 60 and set(counts) == set(scenarios.ROUTE_TYPES)
    assert min(counts.values()) >= 12
    validation = scenarios.split_scenarios("validation", scenarios.SIZES["validation"], config)
    assert collections.Counter(kind for _, kind in validation[:10]) == dict.fromkeys(scenarios.ROUTE_TYPES, 2)
    seeds = [seed for seed, _ in test + validation]
    assert len(set(seeds)) == len(seeds)
    assert {scenarios.split_of(seed) for seed, _ in test} == {"test"}
    assert {scenarios.split_of(seed) for seed, _ in validation} == {"validation"}
    # Each seed's route type is that of the route an environment plans for it, whatever the traffic.
    env = urban.UrbanEnv(dict(num_vehicles=30, images=False))
    for seed, kind in test[:5]:
        _, info = env.reset(seed=seed)
        assert scenarios.route_type(env.route.lanes, env.town) == info["route_type"] == kind
        assert env.step(np.zeros(2))[-1]["route_type"] == kind          # in every step's info too
    # A longer prefix extends the same stream; the CPU preset's town has the same splits.
    assert scenarios.split_seeds("test", 70, config)[:60] == tuple(seed for seed, _ in test)
    assert scenarios.split_seeds("test", 60, dict(config, num_vehicles=30)) == tuple(seed for seed, _ in test)
    with pytest.raises(ValueError, match="split must be one of"):
        scenarios.split_seeds("train", 3, config)


def _episode(kind, completed, collision, progress):
    return evaluation.Episode(0.0, 0.0, 1, collision, completed, progress, [], {}, {}, [], [],
                              seed=2_500_000, route_type=kind)


def test_summaries_report_each_route_type_beside_the_overall_figures():
    summary = evaluation.summarize([_episode("left", True, False, 1.0), _episode("left", False, True, 0.5),
                                    _episode("roundabout", False, False, 0.25)])
    assert summary["route_completion_rate"] == pytest.approx(1 / 3)
    assert summary["route_progress"] == pytest.approx(1.75 / 3)
    assert (summary["completion/left"], summary["collision/left"], summary["route_progress/left"],
            summary["episodes/left"]) == (0.5, 0.5, 0.75, 2.0)
    assert (summary["completion/roundabout"], summary["route_progress/roundabout"]) == (0.0, 0.25)
    assert not any(key.endswith(("/straight", "/right", "/several")) for key in summary)


def test_final_evaluation_on_test_at_another_density(finished_run, tmp_path):
    from experiments import evaluate

    out = tmp_path / "test_split"
    result = evaluate.main(["--run", str(finished_run.run_dir), "--split", "test", "--episodes", "5",
                            "--num_vehicles", "4", "--out", str(out)])
    assert json.loads((out / "summary.json").read_text()) == result
    assert (result["split"], result["num_vehicles"], result["episodes"]) == ("test", 4, 5.0)
    config = training.load_config(finished_run.run_dir).env
    assert [row["seed"] for row in result["rows"]] == list(scenarios.split_seeds("test", 5, config))
    assert [row["route_type"] for row in result["rows"]] == list(scenarios.ROUTE_TYPES)
    for kind, row in zip(scenarios.ROUTE_TYPES, result["rows"]):
        assert result[f"completion/{kind}"] == float(row["route_completed"])
        assert result[f"route_progress/{kind}"] == row["route_progress"]
        assert 0.0 <= row["mask_error_e"] <= 1.0
    with pytest.raises(SystemExit, match="env.num_vehicles=100000 is more than the town holds"):
        evaluate.main(["--run", str(finished_run.run_dir), "--num_vehicles", "100000"])


def test_evaluation_from_a_later_block_of_the_split(finished_run, tmp_path):
    from experiments import evaluate

    result = evaluate.main(["--run", str(finished_run.run_dir), "--split", "test", "--episodes", "5",
                            "--first", "5", "--num_vehicles", "4"])
    config = training.load_config(finished_run.run_dir).env
    assert [row["seed"] for row in result["rows"]] == list(scenarios.split_seeds("test", 10, config)[5:])
    assert [row["route_type"] for row in result["rows"]] == list(scenarios.ROUTE_TYPES)
    assert result["first_scenario"] == 5
    with pytest.raises(SystemExit):                      # a block that would not hold each type once
        evaluate.main(["--run", str(finished_run.run_dir), "--split", "test", "--first", "3"])
    with pytest.raises(ValueError, match="multiple of 5"):
        evaluation.evaluate(None, None, None, None, episodes=1, first=-5)
