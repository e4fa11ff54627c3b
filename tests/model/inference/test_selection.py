import numpy as np
import pytest
import torch

from model.inference.selection import joint_key, latent_distance, rank_order, ranking_norm, verified


def test_rank_by_score_picks_smallest_final_score_norm():
    score = torch.tensor([[5.0, 0, 0, 0, 0, 0], [0, 0, 0, 0.5, 0, 0], [1.0, 1.0, 0, 0, 0, 0]])
    order = rank_order("score", score.norm(dim=1), torch.tensor([0.0, 9.0, 1.0]))
    assert order.tolist() == [1, 2, 0]


def test_rank_by_latent_picks_the_render_closest_to_the_scene_latent():
    z_s = torch.randn(1, 8, 3, generator=torch.Generator().manual_seed(0)).expand(3, 8, 3)
    offsets = torch.tensor([0.3, 0.01, 0.1])
    z_o = z_s + offsets[:, None, None] * torch.tensor([1.0, 0.0, 0.0])
    dist = latent_distance(z_s, z_o)
    torch.testing.assert_close(dist, offsets)
    order = rank_order("latent", torch.tensor([0.0, 5.0, 1.0]), dist)
    assert order.tolist() == [1, 2, 0]


def test_latent_distance_is_mean_not_sum_of_vector_distances():
    z_s = torch.zeros(1, 4, 3)
    z_o = torch.zeros(1, 4, 3)
    z_o[0, 0] = torch.tensor([0.0, 0.0, 2.0])
    assert float(latent_distance(z_s, z_o)) == pytest.approx(0.5)


def test_joint_rule_picks_the_particle_good_by_both_keys_over_one_best_by_either():
    score = torch.tensor([1.0, 1.1, 4.0])  # particle 0 best by score
    latent = torch.tensor([0.3, 0.11, 0.1])  # particle 2 best by latent
    assert rank_order("joint", score, latent).tolist() == [1, 0, 2]
    torch.testing.assert_close(joint_key(score, latent), torch.tensor([4.0, 2.2, 5.0]))


def test_a_pose_that_fits_the_depth_a_fifth_worse_loses_to_one_with_twice_its_score_key():
    """Sensor noise puts a floor under every residual, so a clearly worse fit is only some 20%
    worse by it: the residual's ratio counts to the fourth power (2.07 here), and outweighs a
    score key twice the other's."""
    score = torch.tensor([1.0, 2.0])  # particle 0 best by score
    latent = torch.tensor([0.05, 0.05])
    residual = torch.tensor([0.0060, 0.0050])  # metres: particle 1 fits better
    assert rank_order("joint", score, latent, residual=residual).tolist() == [1, 0]
    torch.testing.assert_close(joint_key(score, latent, residual), torch.tensor([2.0 + 1.2**4, 4.0]))
    assert torch.equal(rank_order("joint", score, latent, residual=1000.0 * residual), torch.tensor([1, 0]))


def test_joint_rule_does_not_depend_on_either_keys_units():
    gen = torch.Generator().manual_seed(0)
    score, latent = torch.rand(50, generator=gen) + 0.1, torch.rand(50, generator=gen) + 0.1
    order = rank_order("joint", score, latent)
    assert torch.equal(rank_order("joint", 1000.0 * score, latent), order)
    assert torch.equal(rank_order("joint", score, 1e-3 * latent), order)
    # Numpy arrays too: evaluate ranks its stored records with the same function.
    np.testing.assert_allclose(joint_key(score.numpy(), latent.numpy()), joint_key(score, latent).numpy(), rtol=1e-6)


def test_unknown_rule_is_rejected():
    with pytest.raises(ValueError, match="selection"):
        rank_order("oracle", torch.zeros(2), torch.zeros(2))


def test_noise_units_weigh_each_dimension_by_its_noise_std():
    # Translation noise 8x smaller than rotation noise: in score units a small translation offset
    # outranks a large rotation one; in noise units the rotation error counts as what it is.
    std = torch.tensor([0.25, 0.25, 0.25, 2.0, 2.0, 2.0]).expand(2, 6)
    score = torch.tensor([[2.0, 0, 0, 0, 0, 0], [0, 0, 0, 0.5, 0, 0]])
    assert rank_order("score", ranking_norm(score, std, "score"), torch.zeros(2)).tolist() == [1, 0]
    noise = ranking_norm(score, std, "noise")
    torch.testing.assert_close(noise, torch.tensor([0.5, 1.0]))
    assert rank_order("score", noise, torch.zeros(2)).tolist() == [0, 1]


def test_unknown_ranking_units_are_rejected():
    with pytest.raises(ValueError, match="rank_units"):
        ranking_norm(torch.zeros(2, 6), torch.ones(2, 6), "radians")


@pytest.mark.parametrize("rule", ["score", "latent", "joint"])
def test_the_depth_check_outweighs_a_slightly_better_key_but_not_a_much_better_one(rule):
    key = torch.tensor([1.0, 1.2, 3.0])
    violation = torch.tensor([0.1, 0.0, 0.0])  # particle 0: a tenth of its surface contradicted
    # weight 20: particle 0's key counts 3x, above 1.2 and level with 3.0 (ties keep particle order)
    order = rank_order(rule, key, key, violation, 20.0)
    assert order.tolist() == [1, 0, 2]
    assert rank_order(rule, key, key, violation, 0.0).tolist() == [0, 1, 2]
    assert verified(key, None, 20.0) is key
