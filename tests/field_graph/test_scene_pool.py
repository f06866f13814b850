"""train.scene_pool: scenes labelled many at once and served a batch at a time, each once."""

import jax
import numpy as np
import pytest

from mjxlab.config import ConfigError
from mjxlab.tasks.field_graph import data as data_lib

CFG = data_lib.SceneDataConfig(max_objects=3, image_size=16, labels="generator")
KEY = jax.random.key(0, impl="rbg")


def positions(batch) -> np.ndarray:
    return np.asarray(batch.objects.pos)


def test_without_a_pool_each_step_draws_the_scenes_it_always_drew():
    sample = data_lib.make_step_sampler(CFG, 4, KEY)
    before = data_lib.make_sampler(CFG, 4)(jax.random.fold_in(KEY, 7))  # the job's draw before pools
    np.testing.assert_array_equal(positions(sample(7)), positions(before))


def test_a_pool_serves_each_scene_once_then_is_relabelled_and_a_resume_sees_the_same_scenes():
    sample = data_lib.make_step_sampler(CFG, 4, KEY, pool=12)
    steps = [positions(sample(step)) for step in range(6)]
    first_pool = np.concatenate(steps[:3])
    assert all(s.shape == (4, 3, 3) for s in steps)
    # 12 different scenes in the first pool (no scene twice), and the second pool is new
    assert len({p.tobytes() for p in first_pool}) == 12
    assert not set(p.tobytes() for p in np.concatenate(steps[3:])) & set(p.tobytes() for p in first_pool)
    # a resumed run (a fresh sampler) asks for step 4 first: the same scenes as the run that went through
    np.testing.assert_array_equal(positions(data_lib.make_step_sampler(CFG, 4, KEY, pool=12)(4)), steps[4])
    np.testing.assert_array_equal(positions(sample(1)), steps[1])  # back to an earlier pool


@pytest.mark.parametrize("pool", [6, 2, -4])
def test_a_pool_that_is_not_a_multiple_of_the_batch_is_a_config_error(pool):
    with pytest.raises(ConfigError, match=r"train.scene_pool=.*multiple of train.batch_size \(4\)"):
        data_lib.make_step_sampler(CFG, 4, KEY, pool=pool)
