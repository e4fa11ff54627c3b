"""model.evaluation.mode_recall and evaluate's modes.csv and summary.json "modes": one evaluate run on
the tiny dataset, and the scoring of hand-made targets."""
import json
from dataclasses import asdict
from itertools import groupby

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.network.checkpoint import save_checkpoint
from particlepose.commands import main as cli
from model.network.config import tiny
from model.data.bop import iter_targets
from model.data.objects import load_models
from model.data.shape_symmetry import FreeAxis
from model.evaluation.records import TargetResult, load_records, read_csv, save_records, write_csv
from model.evaluation.mode_recall import (RECALL_AT, mode_summary, target_modes, without_near_symmetry, write_modes_csv,
                                          write_sets_csv)
from model.evaluation.pose_errors import ACC_THRESHOLD, pose_error
from model.inference.modes import ModeConfig, ModeShape
from model.network.score_model import ScoreModel

PARTICLES = 8


def key(row: dict) -> tuple[int, int, int]:
    return row["scene_id"], row["im_id"], row["obj_id"]


@pytest.fixture(scope="module")
def evaluated(dataset, tmp_path_factory):
    """One evaluate run of an untrained tiny model with the default pipeline (ICP, the depth check,
    the joint rule), but no second look and no BOP19 scores, which modes.csv does not need."""
    folder = tmp_path_factory.mktemp("eval_modes")
    torch.manual_seed(0)
    save_checkpoint(ScoreModel(tiny()), folder / "m")
    out = folder / "eval"
    assert cli(["evaluate", "--data", str(dataset), "--checkpoint", str(folder / "m"), "--out", str(out),
                "--particles", str(PARTICLES), "--steps", "3", "--cache-directions", "16", "--no-second-look",
                "--no-bop19"]) == 0
    records = [r for f in sorted((out / "targets").glob("*.npz")) for r in load_records(f)]
    return out, json.loads((out / "summary.json").read_text()), records


def test_modes_csv_has_the_modes_of_every_target_best_first(evaluated, dataset):
    out, summary, records = evaluated
    assert summary["settings"]["selection"] == "joint"
    picks = {key(r): r for r in read_csv(out / "results.csv")}
    rows = read_csv(out / "modes.csv")
    runs = [(k, list(g)) for k, g in groupby(rows, key=key)]
    by_target = dict(runs)
    assert len(runs) == len(by_target)  # each target's rows together
    assert set(by_target) == set(picks) and len(picks) == summary["targets"] == len(records) > 0
    assert not any(r.failed for r in records)  # so every target has a mode
    shapes = {o: ModeShape.of(m) for o, m in load_models(dataset / "models", [1, 6]).items()}
    for record in records:
        target = by_target[(record.scene_id, record.im_id, record.obj_id)]
        pick = picks[(record.scene_id, record.im_id, record.obj_id)]
        assert len(target) >= 1
        # The first mode is the pick of results.csv, to the last digit written.
        for name in ("R", "t", "score", "time"):
            np.testing.assert_array_equal(target[0][name], pick[name])
        scores = [r["score"] for r in target]
        assert all(a >= b for a, b in zip(scores, scores[1:])) and all(0 < s <= 1 for s in scores)
        # The rows are the modes found again from the saved particles: each row the pose of its mode's
        # best particle, the modes covering every particle.
        order, modes = target_modes(record, shapes[record.obj_id], "joint")
        assert len(target) == len(modes) and sum(m.support for m in modes) == PARTICLES
        for row, m in zip(target, modes):
            i = order[m.members[0]]
            np.testing.assert_allclose(row["R"], record.R[i], atol=1e-8)
            np.testing.assert_allclose(row["t"], record.t[i] * 1000.0, atol=1e-4)
            np.testing.assert_allclose(row["R"] @ row["R"].T, np.eye(3), atol=1e-5)
    assert summary["modes"]["mean_modes"] == pytest.approx(len(rows) / len(records))


def test_summary_modes_recall_is_recomputed_from_modes_csv_and_the_truth(evaluated, dataset):
    out, summary, records = evaluated
    s = summary["modes"]
    assert s["targets"] == summary["targets"]
    assert s["recall@1"] <= s["recall@2"] <= s["recall@3"] <= s["oracle"]
    # The first mode is the joint rule's pick, so recall@1 is its ACC-0.1 pooled over the targets,
    # and the oracle (any particle right) is the oracle rule's.
    assert s["recall@1"] == pytest.approx(summary["rules"]["joint"]["pooled"]["acc"])
    assert s["oracle"] == pytest.approx(summary["rules"]["oracle"]["pooled"]["acc"])
    models = load_models(dataset / "models", [1, 6])
    truth = {(t.scene_id, t.im_id, t.obj_id): t for t in iter_targets(dataset / "test", min_visib_fract=0.1)}
    right = {}
    for k, g in groupby(read_csv(out / "modes.csv"), key=key):
        gt, m = truth[k], models[k[2]]
        points = m.vertices[:: max(1, len(m.vertices) // 4000)]
        right[k] = [pose_error(r["R"], r["t"] / 1000.0, gt.R, gt.t, points, m.symmetric) / m.diameter < ACC_THRESHOLD
                    for r in g]
    for k in RECALL_AT:
        assert s[f"recall@{k}"] == pytest.approx(np.mean([any(v[:k]) for v in right.values()]))
    assert s["first_wrong"] == sum(not v[0] for v in right.values())
    assert 0 <= s["truth_indistinguishable_from_first"] <= s["first_wrong"]
    # The block (obj 6) is declared symmetric: never among the objects without a near-symmetry.
    plain = s["no_near_symmetry"]
    assert 6 not in plain["objects"] and set(plain["objects"]) <= {1}
    assert plain["targets"] == sum(r.obj_id in plain["objects"] for r in records)
    assert s["config"] == asdict(ModeConfig())


# ------------------------------------------------------------------------- hand-made targets


def target(errors, score_key, R, residual=None, violation=None, obj_id=1, im_id=0) -> TargetResult:
    P = len(errors)
    t = np.tile([0.0, 0.0, 0.7], (P, 1))
    return TargetResult(1, im_id, obj_id, False, np.asarray(errors, float), np.asarray(score_key, float),
                        np.full(P, 1e-3), np.asarray(R, float), t, 0.5, violation, 0.0, {}, None,
                        None if residual is None else np.asarray(residual, float))


SHAPES = {1: ModeShape(np.zeros(3), 0.1, np.eye(3)[None])}
# The hand-made fits are made for these, whatever the defaults; any two modes that fit alike are flagged.
TOL = ModeConfig(residual=0.02, violation=0.02, near_symmetric_only=False)


def z(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def test_mode_recall_counts_the_truth_within_the_first_k_modes(tmp_path):
    # Particles in order 0..4 by score: modes (seeds) 0 {0, 3}, 1 {1}, 2 {2, 4}; right: particle 2's pose.
    R = [z(0), z(90), z(200), z(5), z(204)]
    wrong_first = target([0.5, 0.3, 0.02, 0.5, 0.04], [1, 2, 3, 4, 5], R, residual=[2e-3, 9e-3, 2.01e-3, 2e-3, 2e-3])
    right_first = target([0.01, 0.5, 0.5], [1, 2, 3], [z(0), z(1), z(90)], residual=[2e-3, 2e-3, 5e-3], im_id=1)
    s = mode_summary([wrong_first, right_first], SHAPES, {1}, "score", config=TOL)
    assert (s["recall@1"], s["recall@2"], s["recall@3"], s["oracle"]) == (0.5, 0.5, 1.0, 1.0)
    assert s["mean_modes"] == pytest.approx((3 + 2) / 2)
    # The wrong first mode's residual equals the right mode's within the tolerance (mode 1's does not);
    # the second target's modes fit far apart.
    assert (s["first_wrong"], s["truth_indistinguishable_from_first"]) == (1, 1)
    assert s["truth_indistinguishable_share_of_first_wrong"] == 1.0
    plain = s["no_near_symmetry"]
    assert plain["targets"] == 2 and plain["first_mode_empty"] == 0.5 and plain["every_mode_empty"] == 0.5
    write_modes_csv(tmp_path / "modes.csv", [wrong_first, right_first], SHAPES, "score", config=TOL)
    rows = read_csv(tmp_path / "modes.csv")
    assert [r["im_id"] for r in rows] == [0, 0, 0, 1, 1]
    # 1 / (1 + the seed's score key), six digits written
    assert [r["score"] for r in rows] == pytest.approx([1 / 2, 1 / 3, 1 / 4, 1 / 2, 1 / 4], rel=1e-5)
    np.testing.assert_allclose([r["R"] for r in rows], [z(0), z(90), z(200), z(0), z(90)], atol=1e-8)


def test_the_ranking_rule_orders_the_modes_and_the_truth_told_apart_is_not_flagged(tmp_path):
    # Scored by score_key the wrong pose 0 leads; the right pose 1 fits clearly better.
    t = target([0.5, 0.01], [1.0, 2.0], [z(0), z(90)], residual=[4e-3, 2e-3])
    order, modes = target_modes(t, SHAPES[1], "score", config=TOL)
    assert list(order) == [0, 1] and [m.members for m in modes] == [(0,), (1,)]
    assert modes[0].indistinguishable_from == ()
    s = mode_summary([t], SHAPES, set(), "score", config=TOL)
    assert (s["recall@1"], s["recall@2"], s["first_wrong"], s["truth_indistinguishable_from_first"]) == (0, 1, 1, 0)
    assert s["no_near_symmetry"]["targets"] == 0  # no object listed as plain
    # The oracle rule ranks by the error: the right pose first.
    order, modes = target_modes(t, SHAPES[1], "oracle", config=TOL)
    assert list(order) == [1, 0] and mode_summary([t], SHAPES, set(), "oracle", config=TOL)["recall@1"] == 1.0


def test_modes_are_found_in_the_rules_order_with_each_particles_own_fit(tmp_path):
    # Particle order is not rank order: by score the particles rank 1, 3, 4, 2, 0; particle 2 is a
    # near-copy of particle 1, the others turned apart. The truth is particle 4's pose.
    score = [5.0, 1.0, 4.0, 2.0, 3.0]
    R = [z(270), z(0), z(3), z(90), z(180)]
    errors = [0.5, 0.5, 0.5, 0.5, 0.01]
    by_fit = target(errors, score, R, residual=[5.02e-3, 2e-3, 3e-3, 5e-3, 5.01e-3])
    by_depth = target(errors, score, R, residual=np.full(5, 2e-3), violation=np.array([0.9, 0.0, 0.3, 0.5, 0.51]),
                      im_id=1)
    order, modes = target_modes(by_fit, SHAPES[1], "score", config=TOL)
    assert list(order) == [1, 3, 4, 2, 0]
    assert [m.members for m in modes] == [(0, 3), (1,), (2,), (4,)]  # indices into order
    assert [m.indistinguishable_from for m in modes] == [(), (2, 3), (1, 3), (1, 2)]
    _, modes = target_modes(by_depth, SHAPES[1], "score", config=TOL)
    assert [m.indistinguishable_from for m in modes] == [(), (2,), (1,), ()]
    s = mode_summary([by_fit, by_depth], SHAPES, {1}, "score", config=TOL)
    assert (s["recall@1"], s["recall@2"], s["recall@3"]) == (0.0, 0.0, 1.0)
    assert (s["first_wrong"], s["truth_indistinguishable_from_first"]) == (2, 0)
    assert s["no_near_symmetry"]["first_mode_empty"] == 1.0 and s["no_near_symmetry"]["every_mode_empty"] == 0.0
    write_modes_csv(tmp_path / "modes.csv", [by_fit], SHAPES, "score", config=TOL)
    rows = read_csv(tmp_path / "modes.csv")
    np.testing.assert_allclose([r["R"] for r in rows], [z(0), z(90), z(180), z(270)], atol=1e-8)
    assert [r["score"] for r in rows] == pytest.approx([1 / 2, 1 / 3, 1 / 4, 1 / 6], rel=1e-5)


@pytest.mark.parametrize("rule", ["score", "latent", "joint"])
def test_the_first_row_of_modes_csv_is_results_csv_row_under_every_rule(tmp_path, rule):
    # Latent distances in metres, as the engine gives them: results.csv scores them in mm.
    t = target([0.5, 0.01, 0.3, 0.2], [3.0, 1.0, 2.0, 4.0], [z(0), z(90), z(180), z(270)],
               residual=[2e-3, 3e-3, 4e-3, 5e-3])
    t.latent = np.array([1.2e-3, 1.5e-3, 1.0e-3, 3.0e-3])
    write_csv(tmp_path / "results.csv", [t], rule)
    write_modes_csv(tmp_path / "modes.csv", [t], SHAPES, rule, config=TOL)
    pick, rows = read_csv(tmp_path / "results.csv")[0], read_csv(tmp_path / "modes.csv")
    assert len(rows) == 4
    for name in ("R", "t", "score", "time"):
        np.testing.assert_array_equal(rows[0][name], pick[name])
    scores = [r["score"] for r in rows]
    assert scores == sorted(scores, reverse=True) and len(set(scores)) == 4  # falling, told apart


def test_a_failed_target_has_no_mode_and_counts_as_a_miss(tmp_path):
    inf = np.full(3, np.inf)
    failed = TargetResult(1, 0, 1, False, inf, inf, inf, np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3)), 0.0)
    ok = target([0.01, 0.02, 0.5], [1, 2, 3], [z(0), z(2), z(90)], im_id=1)
    assert target_modes(failed, SHAPES[1], "joint", config=TOL)[1] == []
    s = mode_summary([failed, ok], SHAPES, {1}, "joint", config=TOL)
    assert (s["recall@1"], s["oracle"], s["mean_modes"], s["first_wrong"]) == (0.5, 0.5, 1.0, 0)
    write_modes_csv(tmp_path / "modes.csv", [failed, ok], SHAPES, "joint", config=TOL)
    assert [r["im_id"] for r in read_csv(tmp_path / "modes.csv")] == [1, 1]


def test_objects_declared_symmetric_or_with_a_turn_of_their_shape_have_near_symmetries(dataset):
    models = load_models(dataset / "models", [1, 6])
    assert models[6].symmetric and not models[1].symmetric
    assert without_near_symmetry(models, {1, 6}) == {1}
    assert without_near_symmetry(models, {6}) == set()


def test_set_recall_counts_the_truth_in_the_first_mode_or_a_mode_flagged_indistinguishable_from_it(tmp_path):
    # The first target's modes: 0 {0, 3} wrong, 1 {1} wrong and fitting worse, 2 {2, 4} right and fitting
    # as well as mode 0: its set is modes 0 and 2, and holds the truth. The second's first mode is
    # right and stands alone (its other mode fits far worse).
    R = [z(0), z(90), z(200), z(5), z(204)]
    wrong_first = target([0.5, 0.3, 0.02, 0.5, 0.04], [1, 2, 3, 4, 5], R, residual=[2e-3, 9e-3, 2.01e-3, 2e-3, 2e-3])
    right_first = target([0.01, 0.5, 0.5], [1, 2, 3], [z(0), z(1), z(90)], residual=[2e-3, 2e-3, 5e-3], im_id=1)
    # A third whose truth lies only in a mode the depth tells apart from the first: outside the set.
    told_apart = target([0.5, 0.01], [1, 2], [z(0), z(90)], residual=[2e-3, 9e-3], im_id=2)
    s = mode_summary([wrong_first, right_first, told_apart], SHAPES, {1}, "score", config=TOL)
    assert s["recall@1"] == pytest.approx(1 / 3) and s["set_recall"] == pytest.approx(2 / 3)
    assert s["mean_set_size"] == pytest.approx((2 + 1 + 1) / 3)
    assert s["set_per_object"] == {"1": {"targets": 3, "set_recall": pytest.approx(2 / 3),
                                         "mean_set_size": pytest.approx(4 / 3)}}
    assert s["set_recall_mean_over_objects"] == pytest.approx(2 / 3)
    # sets.csv: each target's set in rank order, the poses of the modes' best particles.
    write_sets_csv(tmp_path / "sets.csv", [wrong_first, right_first, told_apart], SHAPES, "score", config=TOL)
    rows = read_csv(tmp_path / "sets.csv")
    assert [r["im_id"] for r in rows] == [0, 0, 1, 2]
    np.testing.assert_allclose(rows[1]["R"], z(200), atol=1e-8)  # mode 2's best particle, not particle 4


def test_evaluate_writes_each_targets_set_beside_its_modes(evaluated):
    out, summary, records = evaluated
    modes = {k: list(g) for k, g in groupby(read_csv(out / "modes.csv"), key=key)}
    sets = {k: list(g) for k, g in groupby(read_csv(out / "sets.csv"), key=key)}
    assert set(sets) == set(modes)
    for k, rows in sets.items():
        # The set starts with the first mode and takes its poses from the modes, in their order.
        poses = [tuple(np.round(r["R"].ravel(), 8)) for r in modes[k]]
        picked = [poses.index(tuple(np.round(r["R"].ravel(), 8))) for r in rows]
        assert picked[0] == 0 and picked == sorted(picked)
    s = summary["modes"]
    assert s["mean_set_size"] == pytest.approx(sum(len(v) for v in sets.values()) / len(sets))
    assert s["recall@1"] <= s["set_recall"] <= s["oracle"]


# ------------------------------------------------------------------------- free axes and twins


CAN = {1: ModeShape(np.zeros(3), 0.1, np.eye(3)[None], axis=np.array([0.0, 0.0, 1.0]),
                    free_axis=FreeAxis(np.array([0.0, 0.0, 1.0]), np.array([0.01, 0.0, 0.0])))}


def test_set_recall_counts_the_truth_turned_about_the_free_axis_and_sets_csv_holds_the_family(tmp_path):
    # The first mode is wrong by ADD, right once turned about the can's axis; the second, turned
    # across the axis, is a mode of its own.
    across = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    t = target([0.4, 0.5], [1.0, 2.0], [z(0), across], residual=[2e-3, 9e-3])
    t.family_errors = np.array([0.02, 0.5])
    s = mode_summary([t], CAN, set(), "score", config=TOL)
    assert s["recall@1"] == 0.0 and s["set_recall"] == 1.0 and s["mean_set_size"] == 1.0
    write_sets_csv(tmp_path / "sets.csv", [t], CAN, "score", config=TOL)
    rows = read_csv(tmp_path / "sets.csv")
    assert len(rows) == 36  # every 10°, the mode's own pose first
    np.testing.assert_allclose(rows[0]["R"], z(0), atol=1e-8)
    np.testing.assert_allclose(rows[0]["t"], [0.0, 0.0, 700.0], atol=1e-3)
    axis_point = np.array([0.01, 0.0, 0.0])
    for k, row in enumerate(rows):
        np.testing.assert_allclose(row["R"], z(10 * k), atol=1e-6)
        # H·T keeps the axis's point where H puts it.
        np.testing.assert_allclose(row["R"] @ axis_point + row["t"] / 1000, axis_point + [0.0, 0.0, 0.7], atol=1e-6)
    write_modes_csv(tmp_path / "modes.csv", [t], CAN, "score", config=TOL)
    assert len(read_csv(tmp_path / "modes.csv")) == 2  # modes.csv: one row a mode, no family


def test_a_twin_ranks_below_its_seed_in_the_records_unless_it_fits_clearly_better():
    # Particle 1 is a twin built from particle 0: the model's key prefers it, the depth does not.
    alike = target([0.5, 0.01], [2.0, 1.0], [z(0), z(180)], residual=[2e-3, 2e-3])
    alike.twin_of = np.array([-1, 0])
    assert alike.pick("score") == 0
    better = target([0.5, 0.01], [2.0, 1.0], [z(0), z(180)], residual=[2e-3, 1.5e-3])
    better.twin_of = np.array([-1, 0])
    assert better.pick("score") == 1
    alike.twin_of = None  # a record of no twins: the keys alone
    assert alike.pick("score") == 1


def test_records_keep_the_family_near_and_twin_fields(tmp_path):
    t = target([0.4, 0.5], [1.0, 2.0], [z(0), z(90)], residual=[2e-3, 9e-3])
    t.family_errors, t.near_errors, t.twin_of = np.array([0.02, 0.5]), np.array([0.01, 0.3]), np.array([-1, 0])
    plain = target([0.4, 0.5], [1.0, 2.0], [z(0), z(90)], residual=[2e-3, 9e-3], obj_id=2)
    save_records(tmp_path / "r.npz", [t, plain])
    a, b = load_records(tmp_path / "r.npz")
    np.testing.assert_array_equal(a.family_errors, t.family_errors)
    np.testing.assert_array_equal(a.near_errors, t.near_errors)
    np.testing.assert_array_equal(a.twin_of, t.twin_of)
    assert b.family_errors is None and b.near_errors is None and b.twin_of is None
    assert a.near_error("joint") == pytest.approx(0.01) and np.isnan(b.near_error("joint"))
