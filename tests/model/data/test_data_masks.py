"""Mask errors: the named ones evaluate applies, and the random segmenter-like ones training draws."""
import numpy as np
import pytest

from model.data.masks import MASK_NOISE_KINDS, MaskNoise, corrupt_mask, grow, perturb_mask, shrink


def rectangle(shape=(80, 100), top=20, left=30, height=40, width=40):
    mask = np.zeros(shape, dtype=bool)
    mask[top:top + height, left:left + width] = True
    return mask


def test_dilate_and_erode_move_every_edge_by_exactly_px():
    mask = rectangle()
    for px in (1, 4, 6):
        grown = perturb_mask(mask, MaskNoise("dilate", px), np.random.default_rng(0))
        assert grown.sum() == (40 + 2 * px) ** 2
        assert (grown == rectangle(top=20 - px, left=30 - px, height=40 + 2 * px, width=40 + 2 * px)).all()
        shrunk = perturb_mask(mask, MaskNoise("erode", px), np.random.default_rng(0))
        assert (shrunk == rectangle(top=20 + px, left=30 + px, height=40 - 2 * px, width=40 - 2 * px)).all()


def test_the_image_border_does_not_erode_and_zero_is_the_identity():
    mask = rectangle(top=0, left=0)
    assert shrink(mask, 3)[0, :37].all()
    for kind in MASK_NOISE_KINDS:
        assert (perturb_mask(mask, MaskNoise(kind, 0), np.random.default_rng(0)) == mask).all()


def test_jitter_moves_the_boundary_in_and_out_within_px():
    mask = rectangle()
    out = perturb_mask(mask, MaskNoise("jitter", 4), np.random.default_rng(3))
    assert (out & ~mask).any() and (mask & ~out).any()  # both ways
    assert not (out & ~grow(mask, 4)).any() and not (shrink(mask, 4) & ~out).any()  # within the band
    again = perturb_mask(mask, MaskNoise("jitter", 4), np.random.default_rng(3))
    assert (out == again).all()


@pytest.mark.parametrize("text, message", [("blur=3", "kind"), ("dilate=-1", "≥ 0"), ("dilate", "KIND=PX"),
                                           ("dilate=two", "integer")])
def test_bad_mask_noise_is_refused_with_the_reason(text, message):
    with pytest.raises(ValueError, match=message):
        MaskNoise.parse(text)


def test_corruption_is_seeded_bounded_and_never_empty():
    mask = rectangle()
    neighbour = rectangle(top=20, left=72, height=40, width=20)
    outs = [corrupt_mask(mask, np.random.default_rng(s), neighbour) for s in range(40)]
    assert all(o.any() for o in outs)
    assert (corrupt_mask(mask, np.random.default_rng(7), neighbour) == outs[7]).all()
    changed = [o for o in outs if (o != mask).any()]
    assert len(changed) >= 25  # most targets get an error; some keep the true mask
    # Errors stay local: nothing farther than the largest growth plus a blob of the mask's size.
    assert not any((o & ~grow(mask, 6 + 4 + 30)).any() for o in outs)
    assert any((o & neighbour).any() for o in outs)  # sometimes a piece of the neighbour
    assert any(o.sum() > mask.sum() for o in outs) and any(o.sum() < mask.sum() for o in outs)


def test_corruption_of_tiny_masks_never_fails_or_empties():
    for size in (1, 2, 3, 5):
        mask = np.zeros((40, 40), dtype=bool)
        mask[20:20 + size, 20:20 + size] = True
        for seed in range(200):
            assert corrupt_mask(mask, np.random.default_rng(seed), neighbours=rectangle((40, 40), 0, 0, 10, 10)).any()
