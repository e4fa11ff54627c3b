"""Mask errors: the named ones evaluate applies, and the random segmenter-like ones training draws."""
import numpy as np
import pytest

from model.data.masks import (MASK_NOISE_KINDS, BoxNoise, MaskNoise, corrupt_mask, grow, noisy_box, perturb_mask,
                              shrink)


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


# ------------------------------------------------------------------- a segmenter's errors, boxes


def test_bleed_grows_onto_the_touching_neighbour_only():
    mask = rectangle(top=20, left=20, height=20, width=20)
    neighbour = rectangle(top=20, left=42, height=20, width=20)  # 2 px to the right
    far = rectangle(top=60, left=20, height=10, width=10)
    out = perturb_mask(mask, MaskNoise("bleed", 5), np.random.default_rng(0), [far, neighbour])
    gained = out & ~mask
    assert gained.any() and not (gained & ~neighbour).any()  # onto the neighbour, nowhere else
    assert (out & mask).sum() == mask.sum()


def test_bleed_without_a_neighbour_in_reach_grows_onto_the_support_below():
    mask = rectangle(top=20, left=20, height=20, width=20)
    out = perturb_mask(mask, MaskNoise("bleed", 4), np.random.default_rng(0), [rectangle(top=0, left=90, height=5, width=5)])
    gained = np.nonzero(out & ~mask)
    assert len(gained[0]) and gained[0].min() >= 30  # the ring's lower part only (the centre row is 29.5)


def test_cut_takes_the_share_on_the_side_facing_the_neighbour():
    mask = rectangle(top=20, left=20, height=20, width=20)
    neighbour = rectangle(top=20, left=50, height=20, width=10)  # to the right
    out = perturb_mask(mask, MaskNoise("cut", share=0.2), np.random.default_rng(0), [neighbour])
    lost = mask & ~out
    assert lost.sum() == 80 and not (out & ~mask).any()
    assert np.nonzero(lost)[1].min() >= 36  # the 4 right-most columns: one piece, facing it


def test_instance_merges_the_nearest_neighbour():
    mask, near, far = rectangle(top=20, left=20, height=10, width=10), rectangle(top=20, left=33, height=10, width=10), \
        rectangle(top=60, left=80, height=10, width=10)
    out = perturb_mask(mask, MaskNoise("instance"), np.random.default_rng(0), [far, near])
    assert (out == (mask | near)).all()
    assert (perturb_mask(mask, MaskNoise("instance"), np.random.default_rng(0)) == mask).all()  # alone in its frame


@pytest.mark.parametrize("text, expected", [("bleed=8", MaskNoise("bleed", 8)), ("cut=0.2", MaskNoise("cut", share=0.2)),
                                            ("instance", MaskNoise("instance"))])
def test_the_new_kinds_parse(text, expected):
    assert MaskNoise.parse(text) == expected


@pytest.mark.parametrize("text, message", [("cut=1.5", "share"), ("cut=x", "share"), ("instance=3", "no size")])
def test_bad_new_kinds_are_refused_naming_the_rule(text, message):
    with pytest.raises(ValueError, match=message):
        MaskNoise.parse(text)


def test_box_noise_scales_and_shifts_within_its_bounds():
    rng = np.random.default_rng(0)
    for _ in range(200):
        x, y, w, h = noisy_box((40, 30, 20, 10), BoxNoise(scale=0.1, shift=0.05), rng)
        assert 18 <= w <= 22 and 9 <= h <= 11
        assert abs(x + w / 2 - 50) <= 1.0 + 1e-9 and abs(y + h / 2 - 35) <= 0.5 + 1e-9
    assert noisy_box((40, 30, 20, 10), BoxNoise(), rng) == (40, 30, 20, 10)
    assert BoxNoise.parse("scale=0.1,shift=0.05") == BoxNoise(0.1, 0.05)
    with pytest.raises(ValueError, match="scale=F,shift=F"):
        BoxNoise.parse("grow=0.1")
