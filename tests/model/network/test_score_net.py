import dataclasses

import pytest
import torch

from model.network.config import cpu, paper, tiny
from model.network.score_model import ScoreModel
from model.se3 import random_rotation


def randomised(model):
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p) / p.shape[-1] ** 0.5)
    return model.eval()


@pytest.mark.parametrize("config", [cpu(), tiny()], ids=lambda c: c.name)
def test_hypothesis_frame_head_is_invariant_to_a_global_motion(config):
    """Moving scene latent, object latent and hypothesis by one rigid motion G leaves the body-frame
    rotation score unchanged and rotates the camera-frame translation score by G."""
    torch.manual_seed(0)
    model = randomised(ScoreModel(config))
    B, D = 4, config.encoder.latent_vectors
    z_s, z_o = torch.randn(B, D, 3), torch.randn(B, D, 3)
    R, t, time = random_rotation(B), torch.randn(B, 3), torch.rand(B)
    G, g = random_rotation(1)[0], torch.tensor([0.3, -0.2, 0.5])
    move = lambda z: z @ G.T + g  # noqa: E731
    with torch.no_grad():
        s = model.score(z_s, z_o, R, t, time)
        s_moved = model.score(move(z_s), move(z_o), G @ R, t @ G.T + g, time)
    torch.testing.assert_close(s_moved[:, 3:], s[:, 3:], atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(s_moved[:, :3], s[:, :3] @ G.T, atol=1e-3, rtol=1e-4)


def test_camera_frame_head_depends_on_the_global_pose():
    """The paper's head sees camera-frame inputs, so the same motion changes its output."""
    torch.manual_seed(0)
    model = randomised(ScoreModel(paper()))
    B, D = 2, paper().encoder.latent_vectors
    z_s, z_o = torch.randn(B, D, 3), torch.randn(B, D, 3)
    R, t, time = random_rotation(B), torch.randn(B, 3), torch.rand(B)
    G = random_rotation(1)[0]
    with torch.no_grad():
        s = model.score(z_s, z_o, R, t, time)
        s_moved = model.score(z_s @ G.T, z_o @ G.T, G @ R, t @ G.T, time)
    assert (s_moved[:, 3:] - s[:, 3:]).abs().max() > 1e-2


def test_split_heads_separate_translation_and_rotation_parameters():
    model = ScoreModel(tiny())
    assert model.score_net.translation_head is not model.score_net.rotation_head
    joint = ScoreModel(dataclasses.replace(tiny(), score_net=dataclasses.replace(tiny().score_net, heads="joint")))
    assert not hasattr(joint.score_net, "translation_head")


def test_the_paired_split_heads_give_the_heads_scores_and_follow_their_training():
    """The inference pairing of the two heads gives what the heads give, and after an optimiser
    step it gives the new heads' scores, not those of the weights it first stacked."""
    torch.manual_seed(0)
    config = cpu()
    model = randomised(ScoreModel(config))
    paired = model.score_net.paired_heads()
    B, D = 5, config.encoder.latent_vectors
    z_s, z_o = torch.randn(B, D, 3), torch.randn(B, D, 3)
    R, t, time = random_rotation(B), torch.randn(B, 3), torch.rand(B)
    with torch.no_grad():
        torch.testing.assert_close(model.score(z_s, z_o, R, t, time, paired), model.score(z_s, z_o, R, t, time),
                                   rtol=1e-4, atol=1e-4)
    before = model.score(z_s, z_o, R, t, time, paired).detach()
    optimiser = torch.optim.SGD(model.score_net.parameters(), lr=0.1)
    model.score(z_s, z_o, R, t, time).pow(2).sum().backward()
    optimiser.step()
    with torch.no_grad():
        after = model.score(z_s, z_o, R, t, time, paired)
        torch.testing.assert_close(after, model.score(z_s, z_o, R, t, time), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(after, before, atol=1e-3)
    assert ScoreModel(dataclasses.replace(config, score_net=dataclasses.replace(config.score_net, heads="joint"))) \
        .score_net.paired_heads() is None
