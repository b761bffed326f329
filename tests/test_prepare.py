"""prepare: a dancer folder from a video. Drawn two-person videos with OpenPose JSON
fixtures (no MediaPipe needed): one dancer kept, gaps, crop, background, bad inputs; and,
when MediaPipe is installed, the same on its own detections."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence
from generator.contract.skeleton import to_body25
from renderer.video import VideoWriter
from train import cli
from renderer.detect.tracking import one_euro
from renderer.detect.backends import mediapipe_available
from train.data.prepare import PrepareConfig, prepare_dancer

SIZE = (160, 120)
T = 36
GAP_SHORT = range(10, 13)  # 3 frames: filled
GAP_LONG = range(22, 33)  # 11 frames: left out


def _people(t: int):
    """Dancer A (waving, standing left) and a smaller B walking across in front of A."""
    from train.data.synthetic.body import NEUTRAL, P, forward

    q = NEUTRAL.copy()
    q[P["r_shoulder"]] = 60 + 50 * np.sin(t / 3)
    q[P["l_shoulder"]] = 30 + 20 * np.cos(t / 4)
    a = forward(q[None], size=SIZE, centre_x=62)[0]
    b = forward(NEUTRAL[None], size=SIZE, centre_x=150 - 130 * t / (T - 1))[0]
    floor = b[:, 1].max()
    b = (b - (b[8, 0], floor)) * 0.7 + (b[8, 0], floor)
    return a, b


def _frame(t: int) -> np.ndarray:
    from train.data.synthetic.dancer import draw_dancer

    a, b = _people(t)
    img = draw_dancer(a, None, "ava", SIZE)
    img_b, mask_b = draw_dancer(b, None, "ben", SIZE, return_mask=True)
    alpha = mask_b[..., None] / 255.0
    return (img * (1 - alpha) + img_b * alpha).astype(np.uint8)


def _write_json(folder: Path, t: int, people) -> None:
    out = [
        {"person_id": [-1], "pose_keypoints_2d": to_body25(kp, np.full(21, c, np.float32)).reshape(-1).tolist()}
        for kp, c in people
    ]
    (folder / f"clip_{t:012d}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": out}))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A drawn two-person video, OpenPose JSON with B listed first and more confident, and
    JSON where A is missing in a short and a long gap."""
    root = tmp_path_factory.mktemp("clip")
    video = root / "two_people.mp4"
    full, gappy = root / "json_full", root / "json_gaps"
    full.mkdir()
    gappy.mkdir()
    with VideoWriter(video, 25, SIZE) as w:
        for t in range(T):
            w.write(_frame(t))
            a, b = _people(t)
            _write_json(full, t, [(b, 0.95), (a, 0.7)])
            missing = t in GAP_SHORT or t in GAP_LONG
            _write_json(gappy, t, [(b, 0.95)] + ([] if missing else [(a, 0.7)]))
    truth = np.stack([_people(t)[0] for t in range(T)])
    return {"root": root, "video": video, "full": full, "gappy": gappy, "truth": truth}


def _in_source(folder: Path):
    """The folder's poses mapped back to source pixels, and its meta."""
    meta = json.loads((folder / "meta.json").read_text())
    seq = PoseSequence.load(folder / "poses.npz")
    boxes = np.asarray(meta["crop_boxes"], np.float32)  # one a kept frame (a zooming crop moves)
    side = (boxes[:, 2] - boxes[:, 0])[:, None, None]
    return seq, seq.keypoints * side / meta["size"][0] + boxes[:, None, :2], meta


def test_keeps_one_dancer_without_switching(clip, tmp_path):
    # the foundation reader (most confident person a frame) would take B every time
    naive = PoseSequence.from_openpose_json(clip["full"])
    assert np.abs(naive.keypoints[:, 8] - clip["truth"][:, 8]).max() > 20
    out = tmp_path / "dancer"
    meta = prepare_dancer(clip["video"], out, openpose_json=clip["full"], config=PrepareConfig(size=64), progress=False)
    seq, kp_src, meta = _in_source(out)
    assert meta["frames_kept"] == T and meta["backend"] == "openpose-json"
    err = np.linalg.norm(kp_src - clip["truth"], axis=-1)[seq.confidence > 0]
    assert np.median(err) < 1.0 and err.max() < 4.0  # A throughout (B is > 20 px away most frames)


def test_short_gaps_filled_long_gaps_left_out(clip, tmp_path):
    out = tmp_path / "dancer"
    meta = prepare_dancer(
        clip["video"], out, openpose_json=clip["gappy"], config=PrepareConfig(size=64, max_gap=8), progress=False
    )
    assert meta["frames_filled"] == len(GAP_SHORT)
    assert meta["frames_left_out"]["long_gap"] == len(GAP_LONG)
    assert meta["frames_kept"] == T - len(GAP_LONG)
    kept = [t for t in range(T) if t not in GAP_LONG]
    assert meta["source_frames"] == kept
    assert meta["segments"] == [[0, GAP_LONG.start], [GAP_LONG.start, T - len(GAP_LONG)]]
    assert meta["clip_starts"] == [0, GAP_LONG.start]
    seq, kp_src, _ = _in_source(out)
    err = np.linalg.norm(kp_src - clip["truth"][kept], axis=-1)
    assert np.median(err[seq.confidence > 0]) < 1.5  # still A after the long gap, B never taken
    filled = [kept.index(t) for t in GAP_SHORT]
    assert np.median(err[filled][seq.confidence[filled] > 0]) < 3.0  # interpolated A, not B
    assert len(list((out / "frames").glob("*.png"))) == meta["frames_kept"]


def test_crop_frames_and_background(clip, tmp_path):
    from train.data.synthetic.appearance import background, get_appearance

    out = tmp_path / "dancer"
    meta = prepare_dancer(
        clip["video"], out, openpose_json=clip["full"], config=PrepareConfig(size=96, crop_mode="fixed"), progress=False
    )
    x0, y0, x1, y1 = meta["crop_box"]
    assert meta["crop_mode"] == "fixed" and abs((x1 - x0) - (y1 - y0)) < 0.05
    truth = clip["truth"]
    assert x0 < truth[..., 0].min() and x1 > truth[..., 0].max() and y0 < truth[..., 1].min()
    frame = cv2.imread(str(out / "frames" / "000005.png"))
    assert frame.shape == (96, 96, 3)
    seq = PoseSequence.load(out / "poses.npz")
    assert seq.size == (96, 96) and len(seq) == T
    present = seq.keypoints[seq.confidence > 0]
    assert present.min() >= 0 and present.max() <= 96
    # the plate shows the room where the dancer stood, not the dancer's clothes
    plate = cv2.cvtColor(cv2.imread(str(out / "background.png")), cv2.COLOR_BGR2RGB).astype(np.float32)
    room = background(get_appearance("ava"), SIZE)
    # the room seen through the crop box, resampled here: not with crop_square, which prepare
    # crops the frames (and so the plate) with, and which would move with a wrong crop
    from conftest import crop_by_hand

    room_crop = crop_by_hand(room, (x0, y0, x1, y1), 96)
    first = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB).astype(np.float32)
    assert np.abs(plate - room_crop).mean() < 0.4 * np.abs(first - room_crop).mean()
    # 2.5 levels on average is the video's own coding noise; a crop 1.5 px off gives 4.6
    assert np.abs(plate - room_crop).mean() < 3.5


def test_one_euro_smooths_still_and_follows_motion():
    rng = np.random.default_rng(0)
    fps, n = 30.0, 120
    still = 0.5 + 0.01 * rng.standard_normal((n, 1, 2))
    out = one_euro(still, np.ones((n, 1), bool), fps)
    assert out[20:].std() < 0.6 * still[20:].std()
    ramp = np.linspace(0, 2, n)[:, None, None] * np.ones((1, 1, 2))  # 0.5 heights per second
    lag = np.abs(one_euro(ramp, np.ones((n, 1), bool), fps) - ramp)[20:].max()
    assert lag < 0.05


def _run_cli(argv, capsys):
    code = cli.main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


def _nothing_left(parent: Path, name: str) -> bool:
    return not (parent / name).exists() and not list(parent.glob(f".{name}.*"))


@pytest.mark.parametrize("kind", ["corrupt", "image", "empty_json", "no_person_json"])
def test_bad_input_one_line_exit_2_nothing_left(kind, clip, tmp_path, capsys):
    video, extra = clip["video"], []
    if kind == "corrupt":
        video = tmp_path / "broken.mp4"
        video.write_bytes(clip["video"].read_bytes()[:64] + bytes(range(256)) * 8)
    elif kind == "image":
        video = tmp_path / "photo.png"
        cv2.imwrite(str(video), _frame(0))
    elif kind == "empty_json":
        (tmp_path / "empty").mkdir()
        extra = ["--openpose-json", str(tmp_path / "empty")]
    else:
        folder = tmp_path / "nobody"
        folder.mkdir()
        for t in range(T):
            _write_json(folder, t, [])
        extra = ["--openpose-json", str(folder)]
    code, err = _run_cli(["prepare", str(video), "-o", str(tmp_path / "out"), *extra], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert _nothing_left(tmp_path, "out")


def test_refuses_to_overwrite_a_foreign_folder(clip, tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "thesis.tex").write_text("precious")
    code, err = _run_cli(
        ["prepare", str(clip["video"]), "-o", str(tmp_path / "out"), "--openpose-json", str(clip["full"])], capsys
    )
    assert code == 2 and "not a dancer folder" in err
    assert (tmp_path / "out" / "thesis.tex").read_text() == "precious"


def test_cli_writes_the_folder(clip, tmp_path, capsys):
    code, err = _run_cli(
        [
            "prepare",
            str(clip["video"]),
            "-o",
            str(tmp_path / "d"),
            "--size",
            "48",
            "--openpose-json",
            str(clip["gappy"]),
            "--max-gap",
            "8",
        ],
        capsys,
    )
    assert code == 0, err
    assert "25 of 36 frames kept" in err
    assert {p.name for p in (tmp_path / "d").iterdir()} >= {
        "frames",
        "poses.npz",
        "meta.json",
        "background.png",
        "background_full.png",
    }
    code, err = _run_cli(
        [
            "prepare",
            str(clip["video"]),
            "-o",
            str(tmp_path / "e"),
            "--size",
            "48",
            "--openpose-json",
            str(clip["gappy"]),
        ],
        capsys,
    )  # the default bridges 11 frames
    assert code == 0 and "36 of 36 frames kept (14 gap-filled" in err


def test_missing_mediapipe_names_the_install(monkeypatch, clip, tmp_path):
    import renderer.detect.backends as pb

    monkeypatch.setattr(pb, "mediapipe_available", lambda: False)
    with pytest.raises(InputError, match=r"pip install --no-deps mediapipe==0\.10\.14"):
        prepare_dancer(clip["video"], tmp_path / "d", progress=False)
    assert _nothing_left(tmp_path, "d")


# --- MediaPipe (skipped when it is not installed) ----------------------------------------

needs_mediapipe = pytest.mark.skipif(not mediapipe_available(), reason="MediaPipe not installed")


@needs_mediapipe
def test_mediapipe_finds_the_astronaut():
    skimage_data = pytest.importorskip("skimage.data")
    from generator.contract.skeleton import J
    from renderer.detect.backends import MediaPipeBackend

    with MediaPipeBackend() as backend:
        people = backend.detect(skimage_data.astronaut())
    assert len(people) >= 1
    kp, cf = people[0]
    assert cf[J["nose"]] > 0.5 and 200 < kp[J["nose"], 0] < 300 and 80 < kp[J["nose"], 1] < 180
    assert kp[J["r_shoulder"], 0] < kp[J["l_shoulder"], 0]  # facing the camera: her right is image left


@needs_mediapipe
def test_mediapipe_prepare_keeps_the_larger_drawn_dancer(clip, tmp_path):
    big = tmp_path / "big.mp4"
    with VideoWriter(big, 25, (320, 240)) as w:  # MediaPipe wants people above ~100 px
        for t in range(0, T, 3):
            w.write(cv2.resize(_frame(t), (320, 240), interpolation=cv2.INTER_CUBIC))
    out = tmp_path / "dancer"
    meta = prepare_dancer(big, out, config=PrepareConfig(size=64), progress=False)
    seq, kp_src, meta = _in_source(out)
    assert meta["backend"] == "mediapipe" and meta["frames_kept"] >= 0.7 * meta["frames_total"]
    truth = clip["truth"][np.arange(0, T, 3)][meta["source_frames"]] * 2
    hips = np.linalg.norm(kp_src[:, 8] - truth[:, 8], axis=-1)
    assert np.median(hips) < 8 and hips.max() < 20  # on A (60 px from B at the closest kept frames)
    assert (out / "masks" / "000000.png").is_file()


@needs_mediapipe
def test_mediapipe_video_without_a_person(tmp_path, capsys):
    from train.data.synthetic.appearance import background, get_appearance

    room = background(get_appearance("ava"), (256, 256))
    video = tmp_path / "room.mp4"
    with VideoWriter(video, 25, (256, 256)) as w:
        for _ in range(6):
            w.write(room)
    code, err = _run_cli(["prepare", str(video), "-o", str(tmp_path / "out")], capsys)
    assert code == 2 and "no person" in err and len(err.splitlines()) == 1
    assert _nothing_left(tmp_path, "out")


def test_crop_square_matches_slicing_and_maps_points():
    from renderer.detect.backends import crop_square

    rng = np.random.default_rng(1)
    frame = rng.integers(0, 255, (90, 120, 3), dtype=np.uint8)
    crop, scale = crop_square(frame, (30, 20, 70, 60), 40)
    assert scale == 1.0 and np.array_equal(crop, frame[20:60, 30:70])
    big = cv2.resize(frame, (1200, 900), interpolation=cv2.INTER_NEAREST)  # 10x: shrunk with an area filter
    crop, scale = crop_square(big, (300, 200, 700, 600), 40)
    assert scale == 0.1 and np.abs(crop.astype(int) - frame[20:60, 30:70]).mean() < 12
    edge, _ = crop_square(frame, (-10, -10, 30, 30), 40)  # reaching outside: edge pixels repeated
    assert np.array_equal(edge[:10, 10:], np.repeat(frame[:1, :30], 10, 0))


def test_background_plate_is_the_median_of_visible_pixels():
    from train.data.prepare import background_plate

    values = [10, 200, 30, 40, 250]
    crops = [np.full((4, 4, 3), v, np.uint8) for v in values]
    masks = [np.zeros((4, 4), np.uint8) for _ in values]
    masks[1][:] = 255  # 200 and 250 hidden everywhere: the median of 10, 30, 40
    masks[4][:] = 255
    masks[0][0, 0] = masks[2][0, 0] = masks[3][0, 0] = 255  # pixel (0, 0) never seen: inpainted
    plate, coverage = background_plate(crops, masks)
    assert plate[1:, 1:].max() == 30 and plate[1:, 1:].min() == 30
    assert coverage == 15 / 16 and abs(int(plate[0, 0, 0]) - 30) <= 2


@needs_mediapipe
def test_mediapipe_finds_a_small_person_in_a_big_frame():
    from renderer.detect.backends import MediaPipeBackend
    from train.data.synthetic.body import NEUTRAL, forward
    from train.data.synthetic.dancer import draw_dancer

    kp = forward(NEUTRAL[None], size=(128, 128))[0]
    frame = np.full((720, 1280, 3), 200, np.uint8)
    frame[500:596, 900:996] = cv2.resize(
        draw_dancer(kp, None, "ava", (128, 128)), (96, 96), interpolation=cv2.INTER_AREA
    )  # a person 60 px tall
    with MediaPipeBackend() as backend:
        people = backend.detect(frame)
    assert len(people) == 1
    # found where she is (coarsely: she is 64 px tall in the tile; the tracker's crops refine it)
    assert np.linalg.norm(people[0].keypoints[8] - (900 + kp[8, 0] * 0.75, 500 + kp[8, 1] * 0.75)) < 15


def _moving_dancer(tmp_path, size, n, pose_at):
    """A grey video of ``n`` frames and an OpenPose folder with one dancer whose frame-t pose
    is ``pose_at(t)``; returns (video, folder, (n, 21, 2) true poses)."""
    video, folder = tmp_path / "moving.mp4", tmp_path / "json"
    folder.mkdir()
    truth = []
    with VideoWriter(video, 25, size) as w:
        for t in range(n):
            kp = pose_at(t)
            truth.append(kp)
            w.write(np.full((size[1], size[0], 3), 90, np.uint8))
            _write_json(folder, t, [(kp, 0.9)])
    return video, folder, np.stack(truth)


def test_a_travelling_dancer_gets_a_following_crop(tmp_path):
    from train.data.synthetic.body import NEUTRAL, forward

    size, n = (480, 120), 30
    video, folder, truth = _moving_dancer(
        tmp_path, size, n, lambda t: forward(NEUTRAL[None], size=size, centre_x=60 + 360 * t / (n - 1))[0]
    )
    out = tmp_path / "dancer"
    meta = prepare_dancer(
        video, out, openpose_json=folder, config=PrepareConfig(size=64, crop_mode="auto"), progress=False
    )
    assert meta["crop_mode"] == "follow" and len(meta["crop_boxes"]) == n
    boxes = np.asarray(meta["crop_boxes"])
    sides = boxes[:, 2] - boxes[:, 0]
    assert np.ptp(sides) < 0.05 and sides[0] < 0.5 * 360  # one size, far smaller than the travel
    assert boxes[-1, 0] - boxes[0, 0] > 200  # it moved with her
    assert all(b[0] < k[:, 0].min() and b[2] > k[:, 0].max() for b, k in zip(boxes, truth))  # she stays inside
    seq = PoseSequence.load(out / "poses.npz")
    mapped = seq.keypoints * sides[:, None, None] / 64 + boxes[:, None, :2]
    # (the One Euro filter lags a little behind a dancer crossing 12 px a frame)
    assert np.abs(mapped - np.stack(truth))[seq.confidence > 0].max() < 4.0


def test_the_zooming_crop_follows_and_fills_and_maps_back(tmp_path):
    """A dancer who walks across and towards the camera (growing 2x): the default crop keeps
    her whole, filling most of it in every frame, its size changes smoothly, and the poses
    map back to the source exactly through the per-frame boxes."""
    from train.data.synthetic.body import NEUTRAL, forward

    size, n = (480, 240), 40

    def pose(t):
        kp = forward(NEUTRAL[None], size=size, centre_x=80 + 300 * t / (n - 1))[0]
        s = 0.5 + 0.5 * t / (n - 1)  # she comes closer: half size to full size
        return (kp - kp[8]) * s + (kp[8, 0], 150 + 60 * s)

    video, folder, truth = _moving_dancer(tmp_path, size, n, pose)
    out = tmp_path / "dancer"
    meta = prepare_dancer(video, out, openpose_json=folder, config=PrepareConfig(size=64), progress=False)
    assert meta["crop_mode"] == "zoom" and (out / "background_full.png").is_file()
    boxes = np.asarray(meta["crop_boxes"])
    side = boxes[:, 2] - boxes[:, 0]
    extent = np.maximum(np.ptp(truth[..., 0], 1), np.ptp(truth[..., 1], 1))
    assert all(
        b[0] < k[:, 0].min() and b[2] > k[:, 0].max() and b[1] < k[:, 1].min() and b[3] > k[:, 1].max()
        for b, k in zip(boxes, truth)
    )  # whole in every frame
    fill = extent / side
    assert fill.min() > 0.5 and np.median(fill) > 0.6  # and filling it (fixed: 0.2-0.4)
    assert side[-1] > 1.3 * side[0]  # it zoomed out as she came closer
    assert np.abs(np.diff(side, 2)).max() < 0.02 * side.mean()  # smoothly
    seq, kp_src, _ = _in_source(out)
    assert np.abs(kp_src - truth)[seq.confidence > 0].max() < 4.0


def test_paste_back_inverts_the_crop():
    from renderer.crop import paste_back
    from renderer.detect.backends import crop_square

    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3)).astype(np.uint8), (9, 9), 3)
    plate = np.zeros_like(frame)
    for box, scale in (((30.0, 20.0, 90.0, 80.0), 1.0), ((-10.5, 40.25, 70.5, 121.25), 0.5)):
        crop, _ = crop_square(frame, box, 96, interpolation=cv2.INTER_LINEAR)
        small = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        back = paste_back(crop, box, np.zeros_like(small), scale=scale, feather=1e-3)
        x0, y0, x1, y1 = (np.asarray(box) * scale + [3, 3, -3, -3]).round().astype(int)
        x0, y0 = max(x0, 0), max(y0, 0)
        assert np.abs(back[y0:y1, x0:x1].astype(int) - small[y0:y1, x0:x1]).mean() < 0.6  # a half-pixel slip: 0.97
        outside = np.ones(small.shape[:2], bool)
        outside[max(y0 - 6, 0) : y1 + 6, max(x0 - 6, 0) : x1 + 6] = False
        assert back[outside].max() == 0  # the plate elsewhere
    assert plate.max() == 0


def test_second_chance_finds_the_dancer_where_the_tracking_crop_lost_her(clip, tmp_path):
    """Where the tracking crop finds no one (a spin, motion blur), the backend's second looks
    are tried in turn; a look that finds someone else (B) is refused by the identity checks
    and the next one, finding A, is taken: the frames are found, not interpolated."""
    from renderer.detect.backends import OpenPoseJsonBackend

    lost = set(range(14, 20))

    class Flaky(OpenPoseJsonBackend):
        single_person = True

        def detect_in(self, frame_rgb, index, box, avoid=None, track=True):
            if index in lost:
                return []
            b, a = self.detect(frame_rgb, index)  # B is listed first in these files
            return [a]

        def second_chance(self, frame_rgb, index, box, avoid=None):
            b, a = self.detect(frame_rgb, index)
            yield [b]  # a look that picks up the wrong person
            yield [a]

    out = tmp_path / "dancer"
    meta = prepare_dancer(
        clip["video"], out, config=PrepareConfig(size=64), backend=Flaky(clip["full"]), progress=False
    )
    assert meta["frames_kept"] == T and meta["frames_filled"] == 0
    assert meta["tracking"]["second_chance"] == len(lost)
    seq, kp_src, _ = _in_source(out)
    err = np.linalg.norm(kp_src - clip["truth"], axis=-1)[seq.confidence > 0]
    assert np.median(err) < 1.0 and err.max() < 4.0  # A in every frame, B never taken


def test_a_drifting_camera_is_held_still(tmp_path):
    """A camera that drifts and shakes over a textured room, with a dancer who stands still in
    the room: prepare finds the camera's path, so the room's plate is sharp, every frame's room
    lines up with it, and the poses are still in the folder (in the camera's reference view)."""
    from renderer.detect import camera
    from train.data.synthetic.body import NEUTRAL, forward
    from train.data.synthetic.dancer import draw_dancer

    size, n = (240, 180), 40
    rng = np.random.default_rng(0)
    room = cv2.GaussianBlur(rng.integers(0, 255, (size[1] + 40, size[0] + 40, 3)).astype(np.uint8), (0, 0), 2)
    room = cv2.normalize(room, None, 0, 255, cv2.NORM_MINMAX)
    shifts = np.stack([6 * np.sin(np.arange(n) / 5), 8 * np.arange(n) / (n - 1)], 1)  # image content moves by this
    still = forward(NEUTRAL[None], size=size, centre_x=120)[0]
    video, folder = tmp_path / "drift.mp4", tmp_path / "json"
    folder.mkdir()
    with VideoWriter(video, 25, size) as w:
        for t in range(n):
            view = cv2.warpAffine(room, np.float32([[1, 0, shifts[t, 0] - 20], [0, 1, shifts[t, 1] - 20]]), size)
            kp = still + shifts[t]
            img, mask = draw_dancer(kp, None, "ava", size, return_mask=True)
            alpha = mask[..., None] / 255.0
            w.write((view * (1 - alpha) + img * alpha).astype(np.uint8))
            _write_json(folder, t, [(kp, 0.9)])
    cfg = PrepareConfig(size=128, crop_mode="fixed")
    meta = prepare_dancer(video, tmp_path / "held", openpose_json=folder, config=cfg, progress=False)
    plain = prepare_dancer(
        video,
        tmp_path / "plain",
        openpose_json=folder,
        progress=False,
        config=PrepareConfig(size=128, crop_mode="fixed", stabilise=False),
    )
    assert meta["camera"] == "stabilised" and plain["camera"] == "not stabilised"
    assert meta["alignment_failed"] == 0 and 7 < meta["largest_motion_px"] < 12  # the path spans 12 x 8 px
    maps = np.asarray(meta["camera_maps"])  # reference -> source: the shift, from a reference
    found = maps[:, :, 2] - maps[0, :, 2]
    assert np.abs(found - (shifts - shifts[0])).max() < 0.5
    seq, kp_src, _ = _in_source(tmp_path / "held")
    assert np.ptp(kp_src[:, 8], 0).max() < 1.0  # the still dancer is still ...
    seq_p, kp_plain, _ = _in_source(tmp_path / "plain")
    assert np.ptp(kp_plain[:, 8], 0).max() > 8  # ... where the camera's view of her moved 8 px
    from renderer.detect.backends import Person, person_mask

    errs = {}
    for name in ("held", "plain"):  # the room of the last frame against the plate
        d = tmp_path / name
        plate = cv2.imread(str(d / "background.png")).astype(float)
        last = cv2.imread(str(d / "frames" / f"{n - 1:06d}.png")).astype(float)
        poses = PoseSequence.load(d / "poses.npz")
        dancer = person_mask(Person(poses.keypoints[-1], poses.confidence[-1]), plate.shape[:2], dilate=0.15)
        errs[name] = np.abs(plate - last)[~dancer.astype(bool)].mean()
    held_err, err = errs["held"], errs["plain"]
    assert held_err < 6 and err > 2 * held_err
    # a still camera is left alone
    fixed = camera.camera_motion(
        np.repeat(cv2.cvtColor(room, cv2.COLOR_RGB2GRAY)[None], 5, 0), np.zeros((5, *room.shape[:2]), bool), 1.0
    )
    assert fixed[1]["camera"] == "fixed" and np.array_equal(fixed[0], camera.identity(5))


def test_prepare_stages_print_progress_lines_off_a_terminal(capsys, monkeypatch):
    """`dance2video-train prepare VIDEO -o DIR 2> log`: each frame pass reports stage, percent and
    time left as plain lines (here every 0 s instead of every 4 s); quiet when progress is off."""
    import renderer.app.progress as progress
    from train.data.prepare import _counted

    monkeypatch.setattr(progress, "INTERVAL", 0.0)
    assert list(_counted(iter(range(5)), "writing frames", 5, True)) == [0, 1, 2, 3, 4]
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "writing frames" in ln]
    assert lines and all(ln.startswith("dance2video-train prepare: writing frames") for ln in lines), lines
    assert any("100 %" in ln or "(5/5" in ln for ln in lines), lines
    assert list(_counted(iter(range(3)), "camera motion", 3, False)) == [0, 1, 2]
    assert "camera motion" not in capsys.readouterr().err


def test_every_pass_of_prepare_reports_progress_off_a_terminal(clip, tmp_path, capsys, monkeypatch):
    """Finding the dancer (the longest pass on a real video), the camera pass and writing
    frames each print their own progress lines to a log. The README's ``-o dancers/me`` in a
    fresh checkout: the folders above the dancer folder are made."""
    import renderer.app.progress as progress

    monkeypatch.setattr(progress, "INTERVAL", 0.0)
    code, err = _run_cli(
        [
            "prepare",
            str(clip["video"]),
            "-o",
            str(tmp_path / "dancers" / "me"),
            "--size",
            "48",
            "--openpose-json",
            str(clip["gappy"]),
            "--max-gap",
            "8",
        ],
        capsys,
    )
    assert code == 0, err
    assert (tmp_path / "dancers" / "me" / "meta.json").is_file()
    for stage in ("finding the dancer", "camera motion", "writing frames"):
        assert any(ln.startswith(f"dance2video-train prepare: {stage}") for ln in err.splitlines()), (stage, err)
