"""Vision front end against ground truth: rendered rotations of a textured scene (tests/synthetic.py)."""

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from synthetic import RotatingView, roll_sequence, rot

from gimbal_vbac.camera.model import load_calibration
from gimbal_vbac.config import load_config, replace_in
from gimbal_vbac.camera.frames import Frame
from gimbal_vbac.vision.tracker import FeatureTracker, LockError, VisionError

REPO = Path(__file__).resolve().parents[2]
CFG = load_config(REPO / "configs" / "sim.yaml")
MODEL = load_calibration(REPO / "calib" / "sim_640x480.yaml")


@pytest.fixture(scope="module")
def view():
    return RotatingView(MODEL, seed=1)


def tracker(**overrides):
    cfg = CFG
    for k, v in overrides.items():
        cfg = replace_in(cfg, k.replace("__", "."), v)
    return FeatureTracker.from_config(cfg, MODEL)


class GroundTruth:
    """Tracking error of every feature: its px against its birth px mapped by the true motion."""

    def __init__(self, view, poses):
        self.view, self.poses, self.birth = view, poses, {}

    def errors(self, i, res):
        for fid, p in zip(res.ids.tolist(), res.px):
            self.birth.setdefault(fid, (i, p.astype(np.float64)))
        out = np.zeros(res.n)
        b = np.array([self.birth[f][0] for f in res.ids.tolist()], int)
        for bi in np.unique(b):
            m = b == bi
            bp = np.array([self.birth[f][1] for f in res.ids[m].tolist()])
            out[m] = np.linalg.norm(res.px[m] - self.view.map_px(bp, *self.poses[bi],
                                                                 *self.poses[i]), axis=1)
        return out

    def desired_errors(self, trk, i, res, ref=0):
        """Desired px of each feature against the true position of its scene point in the ref view."""
        truth = self.view.map_px(res.px, *self.poses[i], *self.poses[ref])
        return np.linalg.norm(trk.desired_px(res) - truth, axis=1)

    def homography_error(self, res, i, ref=0):
        """Max over a grid of reference pixels: estimated ref -> cur vs truth, px."""
        g = np.stack(np.meshgrid(np.linspace(120, 520, 9), np.linspace(90, 390, 7)), -1)
        g = g.reshape(-1, 2)
        xy_ref = MODEL.undistort_points(g)
        H = np.linalg.inv(res.H_cur_to_ref)
        est = MODEL.project(cv2.perspectiveTransform(xy_ref.reshape(-1, 1, 2), H).reshape(-1, 2))
        truth = self.view.map_px(g, *self.poses[ref], *self.poses[i])
        return float(np.linalg.norm(est - truth, axis=1).max())


def run(trk, frames, gt, lock_at=0):
    out = []
    for i, img in enumerate(frames):
        res = trk.update(Frame(img, i / 45.0, i))
        if i == lock_at:
            res = trk.lock()
        out.append((res, gt.errors(i, res)))
    return out


# ------------------------------------------------------------------------------- tracking

@pytest.fixture(scope="module")
def roll_run(view):
    poses = roll_sequence(100)
    rng = np.random.default_rng(7)
    frames = [np.clip(view.render(R, s) + rng.normal(0, 1.0, (480, 640)), 0, 255).astype(np.uint8)
              for R, s in poses]
    trk = tracker()
    gt = GroundTruth(view, poses)
    return trk, gt, run(trk, frames, gt), poses


def test_tracks_pure_rotation_with_roll_and_zoom(roll_run):
    """Roll to +-50 deg at 2 deg/frame, yaw/pitch wander, zoom 1 -> 1.15: no drift."""
    trk, gt, results, poses = roll_run
    assert max(abs(math.degrees(math.atan2(R[1, 0], R[0, 0]))) for R, _ in poses) > 49
    err = np.concatenate([e for _, e in results[1:]])
    assert len(err) > 80 * 99
    assert np.median(err) <= 0.1, np.median(err)
    assert np.percentile(err, 95) <= 0.5, np.percentile(err, 95)
    assert all(r.n >= 60 and not r.lost and r.locked for r, _ in results)
    # desired positions stay those of the reference view (no drift of the lock)
    res, _ = results[-1]
    assert np.median(gt.desired_errors(trk, 99, res)) < 0.1


def test_homography_maps_reference_to_current(roll_run):
    trk, gt, results, _ = roll_run
    worst = max(gt.homography_error(r, i) for i, (r, _) in enumerate(results))
    assert worst < 0.5, worst
    # for pure rotation the normalized homography is the rotation R_ref<-cur (zoom aside)
    res, _ = results[0]
    np.testing.assert_allclose(res.H_cur_to_ref, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("jump_deg", [3.0, 8.0])
def test_predicted_pass_re_searches_a_sudden_jump(view, jump_deg):
    """A steady pan, then a jerk the constant-velocity prediction cannot foresee (3 deg: ~15
    processing px, 8 deg: ~39 px, far beyond the base level's +-4 px): the tracker searches
    that frame again on the full pyramid, and the next one too (the jerk is no velocity to
    carry on), and keeps what the full search alone keeps, as accurately; the steady frames
    need no re-search."""
    yaw = [0.2 * i for i in range(12)]
    yaw += [yaw[-1] + jump_deg + 0.2 * i for i in range(1, 10)]
    poses = [(rot(y, 0.5 * math.sin(i / 5), 0.0), 1.0) for i, y in enumerate(yaw)]
    frames = [view.render(R, z) for R, z in poses]
    predicted, full = tracker(), tracker(tracker__predict=False)
    res_p = run(predicted, frames, GroundTruth(view, poses))
    res_f = run(full, frames, GroundTruth(view, poses))
    assert predicted.retracks == 1 and full.retracks == 0
    for (rp, ep), (rf, ef) in zip(res_p[12:], res_f[12:]):
        assert rp.locked and not rp.lost and rp.n >= rf.n - 2 and rp.n >= 75
        # as accurate as the full search (which itself reaches ~0.1 px median in the frames
        # right after an 8 deg jump: the refinement's single step from a 39 px LK track)
        assert np.median(ep) <= np.median(ef) + 0.02 and np.percentile(ep, 95) < 0.5
    steady = tracker()
    run(steady, frames[:12], GroundTruth(view, poses[:12]))
    assert steady.retracks == 0


def test_result_fields_are_consistent(roll_run):
    trk, _, results, _ = roll_run
    res, _ = results[50]
    n = res.n
    assert res.ids.shape == (n,) and res.ids.dtype == np.int64 and len(set(res.ids)) == n
    assert res.xy_norm.shape == res.xy_desired_norm.shape == (n, 2)
    assert res.px.shape == (n, 2) and res.px.dtype == np.float32
    np.testing.assert_allclose(MODEL.undistort_points(res.px.astype(np.float64)), res.xy_norm,
                               atol=2e-6)
    np.testing.assert_allclose(res.error_norm, res.xy_norm - res.xy_desired_norm)
    assert res.n_inliers == n and res.index == 50 and res.t_capture_s == pytest.approx(50 / 45)
    t = res.times
    assert t.total_ms >= t.flow_ms + t.model_ms + t.refine_ms > 0
    # the controller's view: e = s - s* maps through H to zero (features obey the model)
    back = cv2.perspectiveTransform(res.xy_norm.reshape(-1, 1, 2), res.H_cur_to_ref)
    assert np.abs(back.reshape(-1, 2) - res.xy_desired_norm).max() * MODEL.fx < 0.5


def test_without_refinement_lk_drifts(view):
    """Why the patch refinement exists: frame-to-frame LK alone accumulates its rotation bias."""
    poses = roll_sequence(40)
    frames = [view.render(R, s) for R, s in poses]
    gt = GroundTruth(view, poses)
    results = run(tracker(tracker__refine_patch_px=0), frames, gt)
    err = np.concatenate([e for _, e in results[1:]])
    assert np.median(err) > 0.3


def test_resize_path_for_non_half_processing_size(view):
    """480x320 processing goes through cv2.resize; pixels map back to capture pixels exactly."""
    poses = [(rot(0.2 * i, 0.1 * i, 0.5 * i), 1.0) for i in range(15)]
    frames = [view.render(R, s) for R, s in poses]
    trk = tracker(processing__width=480, processing__height=320)
    assert trk.down.method == "resize"
    gt = GroundTruth(view, poses)
    results = run(trk, frames, gt)
    err = np.concatenate([e for _, e in results[1:]])
    assert np.median(err) < 0.1 and np.percentile(err, 95) < 0.5


# ------------------------------------------------------------------------------- outliers

def test_moving_object_features_rejected(view):
    """A textured block sliding across the view: its features are outliers and are dropped."""
    poses = [(rot(0.3 * i, -0.2 * i, 0.4 * i), 1.0) for i in range(20)]
    block = RotatingView(MODEL, seed=9).tex[:120, :120]
    # the block moves 3 px/frame right and 2 px/frame up relative to the scene behind it
    scene_shift = view.map_px(np.array([[345.0, 245.0]]), *poses[0], *poses[1])[0] - (345, 245)
    vx, vy = scene_shift + (3.0, -2.0)
    frames, boxes = [], []
    for i, (R, s) in enumerate(poses):
        img = view.render(R, s)
        x, y = int(round(270 + vx * i)), int(round(200 + vy * i))
        img[y:y + 120, x:x + 120] = block
        frames.append(img)
        boxes.append((x, y))
    gt = GroundTruth(view, poses)
    trk = tracker()
    results = run(trk, frames, gt)

    def on_block(res, i, margin=4):
        x, y = boxes[i]
        p = res.px
        return ((p[:, 0] > x + margin) & (p[:, 0] < x + 120 - margin) & (p[:, 1] > y + margin)
                & (p[:, 1] < y + 120 - margin))
    first, _ = results[0]
    assert on_block(first, 0).sum() >= 5                   # the block did give features
    assert trk.last.n >= 60
    for i in range(5, 20):
        res, err = results[i]
        born_before = np.array([gt.birth[f][0] < i for f in res.ids.tolist()])
        # no feature that has lived through one motion is on the block
        assert not np.any(on_block(res, i) & born_before), i
        # scene features are accurate, except those the block's edge is covering: they drift
        # until off the model by refine_threshold_px (processing px: x2 in capture px)
        e = err[born_before]
        assert np.median(e) < 0.1 and (e < 0.5).mean() > 0.9, (i, np.median(e))
        assert e.max() < 2 * CFG.tracker.refine_threshold_px + 0.5, (i, e.max())
        assert gt.homography_error(res, i) < 0.5


# ------------------------------------------------------------------------------- re-init

@pytest.mark.parametrize("predict", [True, False])
def test_occlusion_replenish_and_no_drift(view, predict):
    """Half the image covered for 10 frames: new features get correct desired positions.

    Uncovering: the full-pyramid search (predict off) loses the features near the vanishing
    occluder's edge, whose coarse levels it dominates, and replenishes; the predicted pass
    searches the base level around each feature only and keeps nearly all of them."""
    n = 45
    poses = [(rot(4 * math.sin(i / 9), 3 * math.sin(i / 13), 6 * math.sin(i / 11)), 1.0)
             for i in range(n)]
    frames = []
    for i, (R, s) in enumerate(poses):
        img = view.render(R, s)
        if 10 <= i < 20:
            img[:, :320] = 30                                # a hand over the left half
        frames.append(img)
    # (replenish below 85 of the 100: uncovering drops the 10-40 features on the occluder's edge)
    trk = tracker(tracker__redetect_below=85, tracker__predict=predict)
    gt = GroundTruth(view, poses)
    results = run(trk, frames, gt)
    ref_ids = results[0][0].ids.copy()
    ref_desired = dict(zip(ref_ids.tolist(), results[0][0].xy_desired_norm.copy()))
    during = [r for r, _ in results[10:20]]
    assert min(r.n_inliers for r in during) < 70             # features were lost ...
    assert sum(r.n_new for r in during) > 0                  # ... and replenished meanwhile
    lost_at_uncover = results[19][0].n - results[20][0].n_inliers
    if predict:
        assert lost_at_uncover <= 5, lost_at_uncover
    else:
        assert lost_at_uncover >= 10 and sum(r.n_new for r, _ in results[20:]) > 0
    final, err = results[-1]
    assert final.locked and not final.lost and trk.locks == 1 and trk.relocks == 0
    new = np.array([f not in ref_desired for f in final.ids.tolist()])
    assert new.sum() >= 20
    de = gt.desired_errors(trk, n - 1, final)
    # (the issue asks 0.5 px, the brief 0.2 px)
    assert np.median(de[new]) < 0.1 and de[new].max() < 0.2, (np.median(de[new]), de[new].max())
    assert np.median(err) < 0.1 and err.max() < 0.5
    # the reference is unchanged: surviving original features keep their exact s*
    for fid, d in zip(final.ids.tolist(), final.xy_desired_norm):
        if fid in ref_desired:
            np.testing.assert_array_equal(d, ref_desired[fid])
    # in every frame, the features tracked for a few frames agree with the true reference
    # (all but those the occluder's edge is covering right now, which drift until dropped)
    for i in range(1, n):
        res, _ = results[i]
        old = np.array([gt.birth[f][0] == 0 or gt.birth[f][0] <= i - 3 for f in res.ids.tolist()])
        de = gt.desired_errors(trk, i, res)[old]
        assert old.sum() >= 20 and np.median(de) < 0.1 and np.percentile(de, 95) < 0.5, i
        assert de.max() < 2 * CFG.tracker.refine_threshold_px + 0.5, i
    assert gt.homography_error(final, n - 1) < 0.5


def test_lock_relock_unlock_and_loss(view):
    frames = [view.render(rot(0.3 * i, 0, 0.5 * i)) for i in range(6)]
    trk = tracker()
    with pytest.raises(LockError, match="no frame tracked yet"):
        trk.lock()
    r0 = trk.update(frames[0])
    assert not r0.locked and r0.n > 50
    r = trk.lock()
    assert r.locked and trk.locks == 1 and np.array_equal(r.xy_norm, r.xy_desired_norm)
    with pytest.raises(LockError, match="already locked; call relock"):
        trk.lock()
    r2 = trk.update(frames[2])
    desired_before = dict(zip(r2.ids.tolist(), r2.xy_desired_norm))
    # a blank frame: everything is lost, the reference is not reset silently
    blank = trk.update(np.full((480, 640), 128, np.uint8))
    assert blank.lost and blank.locked and blank.n_inliers < CFG.tracker.min_features
    for fid, d in zip(blank.ids.tolist(), blank.xy_desired_norm):
        np.testing.assert_array_equal(d, desired_before[fid])
    assert trk.relocks == 0
    trk.update(frames[3])
    r3 = trk.relock()                                         # explicit, counted
    assert trk.relocks == 1 and r3.relocks == 1 and r3.n >= CFG.detector.min_acquire
    np.testing.assert_allclose(r3.xy_desired_norm, r3.xy_norm)
    r4 = trk.update(frames[4])
    assert r4.locked and not r4.lost and r4.relocks == 1
    trk.unlock()
    assert not trk.update(frames[5]).locked


def test_floating_reference_follows_the_view_until_locked(view):
    trk = tracker()
    poses = [rot(0.5 * i, 0.3 * i, 1.0 * i) for i in range(12)]
    for i, R in enumerate(poses):
        img = view.render(R)
        if i >= 6:
            img[:, :320] = 30                                # force a replenishment
        res = trk.update(img)
        assert not res.locked and trk.locks == 0
        if res.n_new:
            # unlocked, the reference is re-based on the current view when replenishing
            np.testing.assert_allclose(res.xy_desired_norm, res.xy_norm, atol=1e-9)
            np.testing.assert_allclose(res.H_cur_to_ref, np.eye(3), atol=1e-12)
            break
    else:
        pytest.fail("no replenishment happened")
    locked = trk.lock()
    assert locked.locked and np.array_equal(locked.xy_desired_norm, locked.xy_norm)


def test_lock_refused_without_texture(view):
    trk = tracker()
    trk.update(np.full((480, 640), 90, np.uint8))
    with pytest.raises(LockError, match=r"0 features in the detection region, need "
                                        r"detector.min_acquire = 8"):
        trk.lock()
    assert not trk.locked and trk.locks == 0
    # a failed relock keeps the old reference and its features
    img = view.render(np.eye(3))
    trk.update(img)
    ref = trk.lock()
    img[:, :320] = 90
    before = trk.update(img)
    assert 20 <= before.n < ref.n
    trk.det_cfg = dataclasses.replace(trk.det_cfg, min_acquire=500)   # cannot be met
    with pytest.raises(LockError, match="need detector.min_acquire = 500"):
        trk.relock()
    assert trk.locked and trk.relocks == 0
    after = trk.update(img)
    np.testing.assert_array_equal(after.ids, before.ids)
    kept = dict(zip(ref.ids.tolist(), ref.xy_desired_norm))
    for fid, d in zip(after.ids.tolist(), after.xy_desired_norm):
        np.testing.assert_array_equal(d, kept[fid])


def test_bad_frames_one_line_errors():
    trk = tracker()
    with pytest.raises(VisionError) as exc:
        trk.update(Frame(np.zeros((240, 320), np.uint8), 0.0, 7))
    assert str(exc.value) == ("frame 7: expected 640x480 (camera.width x camera.height), "
                              "got 320x240")
    with pytest.raises(VisionError, match="expected a uint8 greyscale"):
        trk.update(np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(VisionError, match="tracker.refine_patch_px: expected 0"):
        tracker(tracker__refine_patch_px=2)


@pytest.mark.parametrize("method", ["auto", "area"])
def test_both_resamplers_track_the_roll_sequence(view, method):
    """Either resampler meets the tracking limits on the roll test (sigma = 1 noise)."""
    poses = roll_sequence(60)
    rng = np.random.default_rng(7)
    frames = [np.clip(view.render(R, s) + rng.normal(0, 1.0, (480, 640)), 0, 255).astype(np.uint8)
              for R, s in poses]
    trk = tracker(processing__downsample=method)
    assert trk.down.method == ("resize" if method == "area" else "pyrdown")
    gt = GroundTruth(view, poses)
    err = np.concatenate([e for _, e in run(trk, frames, gt)[1:]])
    assert np.median(err) <= 0.1 and np.percentile(err, 95) <= 0.5


def test_lk_pass_with_no_points_left(view):
    """All predicted tracks lost after a jerk leave nothing to search again: an empty pass
    (OpenCV returns None for no points; its backward pass used to raise on that, seen when a
    stalled loop delivered a jerk)."""
    trk = tracker()
    frame = view.render(rot(0.0, 0.0, 0.0), 1.0)
    trk.update(Frame(frame, 0.0, 0))
    proc = trk._prev
    q, good = trk._lk_pass(proc, np.zeros((0, 1, 2), np.float32), None, trk._lk_fw)
    assert q.shape == (0, 2) and good.shape == (0,) and good.dtype == bool


def test_relock_to_moves_the_reference_through_a_homography(view):
    """relock_to(G): every desired position becomes G(old desired), the reference -> current
    homography becomes old H G^-1 (so desired ~ H_cur_to_ref(current) still), counted as a
    relock; tracking carries on against the new reference."""
    from gimbal_vbac.vision.geometry import homography_transform
    frames = [view.render(rot(0.2 * i, 0.1 * i, 0.0)) for i in range(5)]
    trk = tracker()
    with pytest.raises(LockError, match="locked reference"):
        trk.relock_to(np.eye(3))
    trk.update(frames[0])
    trk.lock()
    r1 = trk.update(frames[1])
    a = math.radians(0.5)                   # the new reference: 0.5 deg of roll away
    G = np.array([[math.cos(a), -math.sin(a), 0.001], [math.sin(a), math.cos(a), 0.0],
                  [0.0, 0.0, 1.0]])
    r = trk.relock_to(G)
    assert trk.relocks == 1 and r.relocks == 1 and r.locked
    np.testing.assert_allclose(r.xy_desired_norm, homography_transform(G, r1.xy_desired_norm),
                               atol=1e-12)
    np.testing.assert_allclose(r.H_cur_to_ref / r.H_cur_to_ref[2, 2],
                               (G @ r1.H_cur_to_ref) / (G @ r1.H_cur_to_ref)[2, 2], atol=1e-9)
    r2 = trk.update(frames[2])
    assert r2.locked and not r2.lost and r2.relocks == 1
    # the new reference is where G says: the desired positions follow the current ones through it
    np.testing.assert_allclose(homography_transform(r2.H_cur_to_ref, r2.xy_norm),
                               r2.xy_desired_norm, atol=2e-3)
    with pytest.raises(LockError, match="invertible"):
        trk.relock_to(np.zeros((3, 3)))


def test_cropped_lk_pass_is_the_full_image_pass_bit_for_bit(view):
    """The predicted (base-level) pass runs on the images cropped to the tracks' box
    (_lk_pass): its tracks equal the full images' bit for bit, and the check keeps the same
    tracks, on frames moving by up to a few pixels (predicted from the last frame)."""
    frames = [view.render(rot(0.3 * i, -0.2 * i, 0.4 * i)) for i in range(8)]
    trk = tracker()
    trk.update(Frame(frames[0], 0.0, 0))
    trk.lock()
    checked = 0
    for i, frame in enumerate(frames[1:], 1):
        proc = trk.down(frame).copy()
        p0 = trk._feat.pts
        if trk._motion is not None:
            init = cv2.transform(p0, trk._motion)
            q, good = trk._lk_pass(proc, p0, init.copy(), trk._lk_predicted)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(trk._prev, proc, p0, init.copy(),
                                                 **trk._lk_predicted)
            pb, st_b, _ = cv2.calcOpticalFlowPyrLK(proc, trk._prev, p1, p0.copy(), **trk._lk_bw)
            fb = np.abs(pb - p0).reshape(-1, 2).max(1)
            ref_good = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < trk.cfg.fb_threshold_px)
            np.testing.assert_array_equal(q, p1.reshape(-1, 2))
            np.testing.assert_array_equal(good, ref_good)
            assert good.sum() >= 0.9 * len(good)
            checked += 1
        trk.update(Frame(frame, i / 30.0, i))
    assert checked >= 5


def test_refinement_step_by_einsum_is_the_matmul_bit_for_bit():
    """The refinement maps its step through J by einsum (cheaper than the stacked matmul); on
    float32 2x2 maps both form j0 d0 + j1 d1 in the same order, so the bits agree."""
    rng = np.random.default_rng(5)
    J = rng.normal(0.0, 1.5, (5000, 2, 2)).astype(np.float32)
    d = rng.normal(0.0, 0.7, (5000, 2)).astype(np.float32)
    np.testing.assert_array_equal(np.einsum("nij,nj->ni", J, d),
                                  np.matmul(J, d[:, :, None])[:, :, 0])
