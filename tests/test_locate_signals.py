"""What locate makes of bright blobs that are not our blinking lamps: a steady luminaire
("not_blinking") and a lamp blinking a steady tone (an unprovisioned lamp's 10 kHz idle
pattern: "tone", with its frequency).  Neither is a lamp that failed to decode, so neither
turns a frame into decode_failed or one_lamp_only; and a failed decode gives no row time."""
from __future__ import annotations

import pytest

from receiver.camera.profile import default_profile
from receiver.lampdb import Lamp, LampDB
from receiver.locate import STATUS_NO_LAMPS, STATUS_OK, STATUS_ONE_LAMP, locate
from receiver.simulate import Clutter, SimLamp, render

PROFILE = default_profile()            # 4032 x 3024, 11 us rows, 83 us exposure
FOCAL = 3000.0
POSITION = (0.3, 0.0, 0.5)
STEADY = Clutter("disc", (700.0, 700.0), (260.0, 260.0), 0.0, 0.8)
IDLE = SimLamp(None, (0.3, 0.55, 2.5))


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "lamps.db"
    with LampDB(path) as d:
        d.add(Lamp(17, (0.0, 0.0, 2.5), 0.0875))
        d.add(Lamp(42, (0.6, 0.0, 2.5), 0.0875))
    return str(path)


def frame(lamps, clutter, seed=0):
    gray, truth = render(lamps, PROFILE, FOCAL, POSITION, seed=seed, clutter=clutter)
    return gray


def by_signal(fix, signal):
    return [r for r in fix.lamps if r.signal == signal]


def test_steady_disc_and_tone_lamp_beside_two_lamps(db):
    fix = locate(frame([SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5)), IDLE], [STEADY]), db, PROFILE, focal_px=FOCAL)
    assert fix.status == STATUS_OK, fix.message
    assert sorted(r.id for r in fix.lamps if r.used) == [17, 42]
    steady, = by_signal(fix, "not_blinking")
    assert abs(steady.blob.centre_px[0] - 700) < 5 and abs(steady.blob.centre_px[1] - 700) < 5
    tone, = by_signal(fix, "tone")
    assert tone.tone_hz == pytest.approx(10_000, rel=0.005)        # 50 us chips, 1 0 1 0
    j = tone.to_json()
    assert j["signal"] == "tone" and j["tone"]["frequency_hz"] == pytest.approx(10_000, rel=0.005)
    assert fix.row_time_s == pytest.approx(PROFILE.row_time_s, rel=2e-3)


def test_one_lamp_beside_a_steady_light_is_one_lamp_only(db):
    fix = locate(frame([SimLamp(17, (0.0, 0.0, 2.5))], [STEADY]), db, PROFILE)
    assert fix.status == STATUS_ONE_LAMP
    assert "only one blinking lamp" in fix.message and "1 steady bright region(s)" in fix.message


def test_nothing_blinking_frames_is_no_lamps_and_has_no_row_time(db):
    fix = locate(frame([IDLE], [STEADY]), db, PROFILE, focal_px=FOCAL)
    assert fix.status == STATUS_NO_LAMPS
    assert "no blinking lamp" in fix.message and "steady tone" in fix.message
    assert fix.to_json()["row_time_us"] is None          # no valid decode, no measurement


def test_stripes_along_the_other_axis_are_named_with_the_axis(db):
    """Pixels stored turned by 90 degrees (readout along columns) but a profile that says
    rows: not "no lamp-shaped bright blob", but which axis the stripes say."""
    import dataclasses
    columns = dataclasses.replace(PROFILE, readout_axis="columns")
    gray = frame([SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))], [])
    assert locate(gray, db, PROFILE, focal_px=FOCAL).status == STATUS_OK
    gray_c, _ = render([SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5))], columns, FOCAL, POSITION,
                       seed=1, clutter=[])
    wrong = locate(gray_c, db, PROFILE, focal_px=FOCAL)
    assert wrong.status == "readout_axis_mismatch", wrong.message
    assert wrong.readout_axis_detected == "columns" and "set readout_axis to columns" in wrong.message
    assert locate(gray_c, db, columns, focal_px=FOCAL).status == STATUS_OK


def test_annotation_labels_do_not_overlap_in_a_cluster_and_the_header_fits():
    from receiver.image.annotate import _overlap, place_labels, wrap_to_width
    import cv2
    sizes = [(300, 40)] * 8
    anchors = [(900 + 30 * k, 1000 + 20 * k, 60) for k in range(8)]        # eight lamps in a heap
    header = (0, 0, 1700, 200)
    corners = place_labels(sizes, anchors, 1728, 3072, 10, taken=[header])
    boxes = [(x, y, w, h) for (x, y), (w, h) in zip(corners, sizes)]
    for i, a in enumerate(boxes):
        assert 0 <= a[0] and a[0] + a[2] <= 1728 and 0 <= a[1] and a[1] + a[3] <= 3072
        assert not _overlap(a, header)
        assert not any(_overlap(a, b) for b in boxes[i + 1:])
    long = ["decode_failed  [default solver]", "3 lamp ID(s) not decoded (no_valid_frame, window_shorter_than_frame); "
            "2 of them cut by the frame border and some more words to make it long"]
    for line in wrap_to_width(long, 1728 - 40, 1.9, 2):
        assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 1.9, 2)[0][0] <= 1728 - 40


def test_annotation_of_a_frame_with_steady_and_tone_lights(db, tmp_path):
    from receiver.image.annotate import annotate
    gray = frame([SimLamp(17, (0.0, 0.0, 2.5)), SimLamp(42, (0.6, 0.0, 2.5)), IDLE], [STEADY])
    fix = locate(gray, db, PROFILE, focal_px=FOCAL, keep_image=True)
    out = annotate(fix.gray, fix, tmp_path / "a.png")
    import cv2
    img = cv2.imread(str(out))
    assert img.shape[:2] == gray.shape
