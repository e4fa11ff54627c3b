import torch

from model.inference.encoding import Encoder


def test_a_compiled_encoder_sees_only_power_of_two_chunks_and_warms_them_all(tiny_model):
    sizes = []

    def recording_encoder(chunk):
        sizes.append(len(chunk))
        return tiny_model.encode(chunk)

    # The recording function stands in for torch.compile's wrapper.
    config = tiny_model.config
    encoder = Encoder(recording_encoder, recording_encoder, config.cloud.points, config.encoder.latent_vectors,
                      torch.device("cpu"), batch=8, compiled=True)
    encoder.warm_up()
    assert sizes == [1, 2, 4, 8]
    sizes.clear()
    clouds = torch.randn(11, config.cloud.points, 3) * 0.1
    out = encoder(clouds)
    assert sizes == [8, 4] and out.shape[0] == 11  # 3 left over: padded to 4, the padding dropped
    torch.testing.assert_close(out, tiny_model.encode(clouds), rtol=1e-4, atol=1e-5)
