"""dhc-make-instances: validation sets by the test sets' recipe, readable by dhc-eval."""

import numpy as np

from dhc_ros.tools.make_instances import main
from sim_world.instances import load_npz, random_instance


def test_sets_follow_the_recipe_and_load_as_test_sets(tmp_path, capsys):
    assert main(["--agents", "3", "5", "--seed", "7", "--count", "4", "--size", "12", "--out-dir", str(tmp_path)]) == 0
    five = load_npz(tmp_path / "12x12_5agents_0.3density_seed7.npz")
    assert len(five) == 4 and all(inst.num_agents == 5 and inst.grid.shape == (12, 12) for inst in five)
    # each set draws from its own stream [seed, agents], so asking for other counts beside it changes nothing
    rng = np.random.default_rng([7, 5])
    for inst in five:
        expected = random_instance(rng, 12, 5, 0.3)
        assert (inst.grid == expected.grid).all() and (inst.starts == expected.starts).all()
        assert (inst.goals == expected.goals).all()
    assert "12x12_3agents_0.3density_seed7.npz: 4 instances, 3 agents" in capsys.readouterr().out


def test_impossible_sets_are_refused_by_agent_count(tmp_path, capsys):
    assert main(["--agents", "200", "--seed", "1", "--count", "1", "--size", "10", "--out-dir", str(tmp_path)]) == 2
    assert "--agents 200: could not place 200 agents on a 10x10 map" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
