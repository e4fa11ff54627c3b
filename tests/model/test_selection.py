import pytest
import torch

from model.selection import latent_distance, rank_order


def test_rank_by_score_picks_smallest_final_score_norm():
    score = torch.tensor([[5.0, 0, 0, 0, 0, 0], [0, 0, 0, 0.5, 0, 0], [1.0, 1.0, 0, 0, 0, 0]])
    order = rank_order("score", score.norm(dim=1), torch.tensor([0.0, 9.0, 1.0]))
    assert order.tolist() == [1, 2, 0]


def test_rank_by_latent_picks_the_render_closest_to_the_scene_latent():
    z_s = torch.randn(1, 8, 3).expand(3, 8, 3)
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


def test_unknown_rule_is_rejected():
    with pytest.raises(ValueError, match="selection"):
        rank_order("oracle", torch.zeros(2), torch.zeros(2))
