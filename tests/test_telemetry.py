"""GoPro telemetry: the parser against files the tests write, and against real GoPro samples."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from reeffield.synth import DiveSpec, write_dive
from reeffield.synth import gpmf
from reeffield.telemetry import parse_klv, read_telemetry

GOPRO = Path(__file__).resolve().parents[2] / "shared" / "data" / "gopro"
needs_gopro = pytest.mark.skipif(not GOPRO.is_dir(), reason="../shared/data/gopro is not here")
CODEC = "h264"  # PyAV's own libx264: no system ffmpeg needed


@pytest.fixture(scope="module")
def dive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tel") / "d"
    write_dive(DiveSpec(seed=5, width=64, height=48, duration_s=2.5, gt_every=100, codec=CODEC, markers=0), out)
    return out


def _gravity_csv(folder: Path) -> np.ndarray:
    with open(folder / "gt/gravity.csv") as f:
        return np.array([[float(r["gx"]), float(r["gy"]), float(r["gz"])] for r in csv.DictReader(f)])


def test_synthetic_dive_carries_grav_per_frame(dive):
    tel = read_telemetry([dive / "dive.mp4"])
    assert tel.warnings == []
    assert tel.camera.startswith("HERO10") and tel.firmware and tel.lens == "L" and tel.stabilization == "N"
    g = tel.streams["GRAV"]
    truth = _gravity_csv(dive)
    assert g.values.shape == truth.shape
    assert np.abs(g.values - truth).max() < 1e-4  # int16 / 32767 quantisation
    assert np.allclose(g.times, np.arange(len(truth)) / 30.0, atol=1e-6)
    assert np.allclose(tel.gravity_at(np.array([0.5 / 30])), (truth[0] + truth[1]) / 2 / np.linalg.norm(
        (truth[0] + truth[1]) / 2), atol=1e-3)


def test_64bit_mdat_and_co64(tmp_path, dive):
    """Files over 4 GB use 64-bit box sizes and co64 offsets: written here on a small file."""
    src = dive / "dive.mp4"
    # rebuild: strip nothing, append a second gpmd track written the large way
    dst = tmp_path / "large.mp4"
    shutil.copy(src, dst)
    g = _gravity_csv(dive)
    gpmf.add_gpmf_track(dst, [gpmf.gravity_payload(g[:30]), gpmf.gravity_payload(g[30:])], [1.0, len(g[30:]) / 30],
                        gpmf.udta_gpmf("HERO12 Black", "L", 90.0, "N"), large=True)
    raw = dst.read_bytes()
    assert b"co64" in raw
    tel = read_telemetry([dst])
    assert tel.camera == "HERO12 Black"
    # the first gpmd track still wins and reads the same
    assert np.abs(tel.streams["GRAV"].values - g).max() < 1e-4


def test_chapters_are_one_timeline(dive):
    tel = read_telemetry([dive / "dive.mp4", dive / "dive.mp4"])
    t = tel.streams["GRAV"].times
    n = len(_gravity_csv(dive))
    assert len(t) == 2 * n
    assert np.all(np.diff(t) > 0)
    assert abs(t[n] - 2.5) < 1e-6


def test_truncated_file_warns_and_falls_back(tmp_path, dive):
    cut = tmp_path / "cut.mp4"
    data = (dive / "dive.mp4").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    tel = read_telemetry([cut])
    assert not tel.has_gravity and tel.warnings


def test_corrupt_payload_is_skipped_with_a_warning(tmp_path, dive):
    bad = tmp_path / "bad.mp4"
    data = bytearray((dive / "dive.mp4").read_bytes())
    i = data.find(b"DEVC")
    data[i:i + 16] = b"\xff" * 16  # the first payload's header is garbage
    bad.write_bytes(bytes(data))
    tel = read_telemetry([bad])
    assert any("unreadable" in w for w in tel.warnings)
    assert tel.has_gravity and len(tel.streams["GRAV"].times) == 75 - 30


def test_not_an_mp4(tmp_path):
    f = tmp_path / "x.mp4"
    f.write_bytes(b"not a video at all")
    tel = read_telemetry([f])
    assert tel.warnings and not tel.streams


def test_klv_roundtrip():
    payload = gpmf.gravity_payload(np.array([[0.0, 1.0, 0.0], [0.6, 0.8, 0.0]]))
    tree = parse_klv(payload)
    assert tree[0].key == "DEVC"
    keys = [c.key for strm in tree[0].children if strm.key == "STRM" for c in strm.children]
    assert "GRAV" in keys and "SCAL" in keys


@needs_gopro
def test_gopro_max_facts():
    tel = read_telemetry([GOPRO / "max-heromode.mp4"])
    assert tel.camera == "GoPro Max" and tel.firmware == "H19.03.01.30.00"
    assert tel.lens == "W" and abs(tel.fov_deg - 137.39) < 0.01 and tel.stabilization == "Y"
    assert tel.payloads == 11
    for key, n in {"GRAV": 316, "CORI": 316, "IORI": 316, "ACCL": 2082, "GYRO": 2082}.items():
        assert len(tel.streams[key].times) == n, key
    assert np.allclose(tel.streams["GRAV"].values[0], (0.0472, 0.9900, 0.1327), atol=1e-4)
    assert np.allclose(tel.streams["CORI"].values[0], (0.99988, 0.00507, -0.01205, -0.00623), atol=1e-5)
    assert any("stabilisation" in w for w in tel.warnings)
    assert "MAGN" in tel.streams and "GPS5" in tel.streams


@needs_gopro
def test_karma_has_no_gravity():
    tel = read_telemetry([GOPRO / "karma.mp4"])
    assert len(tel.streams["ACCL"].times) == 2397 and len(tel.streams["GYRO"].times) == 4795
    assert not tel.has_gravity and "CORI" not in tel.streams
    assert tel.camera is None  # no udta GPMF
    assert any("no gravity stream" in w for w in tel.warnings)


@needs_gopro
@pytest.mark.parametrize("name, streams", [
    ("hero11.raw", {"GRAV", "CORI", "IORI", "ACCL", "GYRO", "GPS5"}),
    ("hero5.raw", {"ACCL", "GYRO", "GPS5"}),
    ("hero6.raw", {"ACCL", "GYRO"}),
    ("hero6+ble.raw", {"ACCL", "GYRO"}),
    ("karma.raw", {"ACCL", "GYRO"}),
    ("Fusion.raw", {"ACCL", "GYRO"}),
])
def test_raw_payloads(name, streams):
    from reeffield.telemetry import _streams_of_payload

    tree = parse_klv((GOPRO / name).read_bytes())
    found = _streams_of_payload(tree)
    assert streams <= set(found)
    if name == "hero11.raw":
        assert len(tree) == 11  # 11 payloads back to back
        g = found["GRAV"]
        assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=0.05)
    if name == "hero6+ble.raw":
        assert sum(1 for d in tree if d.key == "DEVC") == 2
