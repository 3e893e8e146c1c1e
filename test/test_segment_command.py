"""``rf-annotate segment`` on tiny synthetic RGB-D frames: PNG pairs, a UCN-layout folder, a
recording, and every kind of bad input (exit status 2, one ``ERROR:`` line, no output left).

The frames are rendered analytically: a 64x48 camera looks at a table whose normal is tilted
40 degrees from image-up (the optical axis meets it at 0.8 m), with a red and a blue box
standing on it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bagtools import CAMERA, TOPICS, write_bag
from PIL import Image

from rf_annotate_core import conversions as cv
from rf_annotate_core.cli import main
from rf_annotate_core.commands.segment import camera_pose, read_intrinsics, renumbered
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import quaternion_of, transform_from
from rf_annotate_core.output import read_png16
from rf_annotate_core.segmentation import SEGMENTERS
from rf_annotate_core.types import CameraIntrinsics
from rf_annotate_core.typestore import typestore

W, H = 64, 48
INTR = CameraIntrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=W, height=H)
TILT_DEG = 40.0
NORMAL = (0.0, -np.cos(np.deg2rad(TILT_DEG)), -np.sin(np.deg2rad(TILT_DEG)))
"""The table's normal in the camera's optical frame (towards the camera)."""
UP = [f'{v:.6f}' for v in NORMAL]
BOXES = (((-0.20, -0.05), (-0.05, 0.10), 0.12), ((0.06, 0.21), (-0.05, 0.10), 0.08))
"""(x range, y range, height) of each box on the table (m, table coordinates)."""
COLOURS = np.array([[150, 150, 140], [200, 40, 40], [40, 60, 200]], dtype=np.uint8)
SEG = ['--segmenter', 'classical', '--no-progress']


def render(shift_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 colour, (H, W) uint16 depth (mm) and (H, W) box ids of the scene.

    Args:
        shift_m: Moves both boxes along the table's x axis (m).
    """
    normal = np.asarray(NORMAL)
    e1 = np.array([1.0, 0.0, 0.0])
    rot = np.stack([e1, np.cross(normal, e1), normal])  # camera -> table axes (rows)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1)
    d = rays @ rot.T
    o = rot @ -np.array([0.0, 0.0, 0.8])  # the camera in table coordinates
    down = d[..., 2] < 0
    t_best = np.where(down, -o[2] / np.where(down, d[..., 2], -1.0), np.inf)
    ids = np.zeros((H, W), dtype=np.int32)
    for k, ((x0, x1), (y0, y1), h) in enumerate(BOXES, start=1):
        lo, hi = np.array([x0 + shift_m, y0, 0.0]), np.array([x1 + shift_m, y1, h])
        with np.errstate(divide='ignore', invalid='ignore'):
            ta, tb = (lo - o) / d, (hi - o) / d
        near, far = np.minimum(ta, tb).max(axis=-1), np.maximum(ta, tb).min(axis=-1)
        hit = (near <= far) & (near > 0) & (near < t_best)
        t_best = np.where(hit, near, t_best)
        ids[hit] = k
    depth = t_best * rays[..., 2]
    mm = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).astype(np.uint16)
    return COLOURS[ids], mm, ids


def write_pair(folder: Path, stem: str, shift_m: float = 0.0) -> tuple[Path, Path, np.ndarray]:
    """Write ``stem-color.png`` and ``stem-depth.png``; returns the paths and the box ids."""
    folder.mkdir(parents=True, exist_ok=True)
    color, depth, ids = render(shift_m)
    c, d = folder / f'{stem}-color.png', folder / f'{stem}-depth.png'
    Image.fromarray(color).save(c)
    Image.fromarray(depth).save(d)
    assert Image.open(d).mode.startswith('I')  # written as a 16-bit PNG
    return c, d, ids


def write_json(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data), encoding='utf-8')
    return path


PLAIN = {'fx': INTR.fx, 'fy': INTR.fy, 'cx': INTR.cx, 'cy': INTR.cy, 'width': W, 'height': H}
UCN = {'img_width': W, 'img_height': H, 'fx': INTR.fx, 'fy': INTR.fy, 'x_offset': INTR.cx,
       'y_offset': INTR.cy}
ROS = {'k': INTR.k.reshape(-1).tolist(), 'width': W, 'height': H}


def assert_two_boxes(labels: np.ndarray, ids: np.ndarray) -> None:
    """Two instances, each covering one box (IoU > 0.8)."""
    assert labels.dtype == np.uint16
    assert sorted(np.unique(labels).tolist()) == [0, 1, 2]
    for box in (1, 2):
        best = max(np.sum((labels == k) & (ids == box)) / np.sum((labels == k) | (ids == box))
                   for k in (1, 2))
        assert best > 0.8


def no_partial_output(parent: Path) -> bool:
    return not any('.partial-' in p.name for p in parent.iterdir())


# --- what is read ----------------------------------------------------------------------------

@pytest.mark.parametrize('form', [PLAIN, UCN, ROS, {k: v for k, v in PLAIN.items()
                                                    if k not in ('width', 'height')}])
def test_intrinsics_in_each_accepted_form_read_the_same(tmp_path, form):
    got = read_intrinsics(write_json(tmp_path / 'cam.json', form))
    assert got.for_size(W, H, tmp_path) == INTR


@pytest.mark.parametrize('up', [(0, -1, 0), NORMAL, (0, 0, 2), (1, 0, 0), (-0.3, 0.2, -5)])
def test_the_camera_pose_maps_up_to_world_z(up):
    t = camera_pose(up)
    r = t[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r @ (np.asarray(up) / np.linalg.norm(up)), [0, 0, 1], atol=1e-12)
    np.testing.assert_array_equal(t[:3, 3], 0.0)


def test_labels_are_renumbered_one_to_n_with_their_areas():
    labels, areas = renumbered(np.array([[0, 7, 7], [3, 3, 3]], dtype=np.int32))
    np.testing.assert_array_equal(labels, [[0, 2, 2], [1, 1, 1]])
    assert areas == (3, 2)


# --- the command -----------------------------------------------------------------------------

def test_pairs_give_labels_overlays_and_segments_json(tmp_path, capsys):
    c0, d0, ids0 = write_pair(tmp_path / 'in', 'a')
    c1, d1, ids1 = write_pair(tmp_path / 'in', 'b', shift_m=0.03)
    cam = write_json(tmp_path / 'cam.json', PLAIN)
    out = tmp_path / 'out'
    # the second pair comes after the options
    assert main(['segment', str(c0), str(d0), '--intrinsics', str(cam), str(c1), str(d1),
                 '--out', str(out), '--up', *UP, *SEG]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith('000000: 2 instances, ')
    assert printed[1].startswith('000001: 2 instances, ')
    assert printed[2].startswith('2 frames, 4 instances, ')
    for name, ids in (('000000', ids0), ('000001', ids1)):
        labels = read_png16(out / 'labels' / f'{name}.png')
        assert_two_boxes(labels, ids)
        with Image.open(out / 'overlays' / f'{name}.png') as pic:
            assert (pic.mode, pic.size) == ('RGB', (W, H))
    seg = json.loads((out / 'segments.json').read_text())
    assert seg['segmenter'] == {'name': 'classical', 'options': {}}
    assert seg['up_camera'] == pytest.approx(list(NORMAL), abs=1e-6)
    first = seg['frames'][0]
    assert (first['color'], first['depth']) == (str(c0), str(d0))
    assert (first['width'], first['height'], first['instances']) == (W, H, 2)
    labels = read_png16(out / first['labels'])
    assert first['area_px'] == {str(k): int(np.sum(labels == k)) for k in (1, 2)}
    assert first['ms'] > 0
    assert seg['total']['frames'] == 2
    assert seg['total']['instances'] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ['cam.json', 'in', 'out']


def test_a_folder_in_the_ucn_demo_layout_is_read_with_its_camera_params(tmp_path, capsys):
    folder = tmp_path / 'demo'
    _c, _d, ids = write_pair(folder, '000003')
    write_pair(folder, '000007', shift_m=-0.02)
    Image.fromarray(render()[0]).convert('RGBA').save(folder / '000009-color.png')  # no depth
    write_json(folder / 'camera_params.json', UCN)
    out = tmp_path / 'out'
    assert main(['segment', str(folder), '--out', str(out), '--up', *UP, '--no-overlays',
                 *SEG]) == 0
    captured = capsys.readouterr()
    assert '000009-color.png has no 000009-depth.png' in captured.err
    assert [ln.split(':')[0] for ln in captured.out.splitlines()[:2]] == ['000003', '000007']
    assert sorted(p.name for p in (out / 'labels').iterdir()) == ['000003.png', '000007.png']
    assert not (out / 'overlays').exists()
    assert_two_boxes(read_png16(out / 'labels' / '000003.png'), ids)
    seg = json.loads((out / 'segments.json').read_text())
    assert seg['intrinsics'] == str(folder / 'camera_params.json')
    assert 'overlay' not in seg['frames'][0]


def test_an_rgba_colour_image_is_converted_with_a_note(tmp_path, capsys):
    c, d, ids = write_pair(tmp_path, 'a')
    Image.open(c).convert('RGBA').save(c)
    cam = write_json(tmp_path / 'cam.json', ROS)
    assert main(['segment', str(c), str(d), '--intrinsics', str(cam), '--out',
                 str(tmp_path / 'out'), '--up', *UP, *SEG]) == 0
    assert 'RGBA image converted to 8-bit RGB' in capsys.readouterr().err
    assert_two_boxes(read_png16(tmp_path / 'out' / 'labels' / '000000.png'), ids)


def _pitched_bag(path: Path, skip_topics: tuple[str, ...] = ()) -> Path:
    """write_bag's recording with the scene's images and a camera pitched down by the table's
    tilt, so the recording's poses make the table level in the world."""
    f = cv.rosbags_factory(typestore())
    color, depth, _ids = render()
    pitch = transform_from([0, 0, 0], [0, np.sin(np.deg2rad(TILT_DEG) / 2), 0,
                                       np.cos(np.deg2rad(TILT_DEG) / 2)])
    optical = pitch @ transform_from([0, 0.015, 0], [-0.5, 0.5, -0.5, 0.5])
    edges = [('camera_pose_frame', 'camera_link', transform_from([0, 0, 0.02], [0, 0, 0, 1])),
             ('camera_link', CAMERA, transform_from(optical[:3, 3], quaternion_of(optical))),
             ('camera_pose_frame', 'rfid_antenna', transform_from([0, 0, -0.1], [0, 0, 0, 1]))]

    def edit(topic: str, msg: object, stamp: int) -> object:
        if topic == TOPICS.color:
            return cv.rgb_to_image(color, stamp, CAMERA, f)
        if topic == TOPICS.depth:
            return cv.depth_to_image(depth / 1000.0, stamp, CAMERA, f)
        if topic == TOPICS.camera_info:
            return cv.intrinsics_to_camera_info(INTR, stamp, CAMERA, f)
        if topic == TOPICS.tf_static:
            return cv.tf_message(edges, stamp, f)
        return msg

    return write_bag(path, frames=6, edit=edit, skip_topics=skip_topics)


def test_a_recording_is_segmented_with_its_own_poses(tmp_path, capsys):
    bag = _pitched_bag(tmp_path / 'bag')
    out = tmp_path / 'out'
    # no --up: the table is level only through the recording's camera pose
    assert main(['segment', '--bag', str(bag), '--every', '2', '--max-frames', '2',
                 '--out', str(out), *SEG]) == 0
    assert [ln.split(':')[0] for ln in capsys.readouterr().out.splitlines()[:2]] == [
        '000000', '000002']
    ids = render()[2]
    for name in ('000000', '000002'):
        assert_two_boxes(read_png16(out / 'labels' / f'{name}.png'), ids)
    seg = json.loads((out / 'segments.json').read_text())
    assert seg['bag'] == str(bag)
    assert [fr['frame'] for fr in seg['frames']] == [0, 2]
    assert all(fr['stamp_ns'] > 0 for fr in seg['frames'])


def test_a_recording_made_without_a_reader_is_segmented(tmp_path, capsys):
    bag = _pitched_bag(tmp_path / 'camera_only', skip_topics=(TOPICS.tag_reads,))
    out = tmp_path / 'out'
    assert main(['segment', '--bag', str(bag), '--max-frames', '1', '--out', str(out),
                 *SEG]) == 0
    assert capsys.readouterr().out.startswith('000000: 2 instances')


def test_frames_carry_the_up_given_or_the_recordings_pose(tmp_path, capsys, monkeypatch):
    seen: list[np.ndarray] = []

    class Recorder:
        name = 'recorder'

        def segment(self, frame):
            seen.append(np.array(frame.t_world_camera))
            return np.zeros(frame.depth.shape, dtype=np.int32)

    def up_of(t: np.ndarray) -> np.ndarray:
        return t[:3, :3].T @ [0.0, 0.0, 1.0]  # world +z in the camera frame

    monkeypatch.setitem(SEGMENTERS, 'recorder', lambda **_: Recorder())
    rec = ['--segmenter', 'recorder', '--no-progress', '--no-overlays']
    c, d, _ = write_pair(tmp_path / 'in', 'a')
    cam = write_json(tmp_path / 'cam.json', PLAIN)
    pair = [str(c), str(d), '--intrinsics', str(cam)]
    assert main(['segment', *pair, '--out', str(tmp_path / 'o1'), *rec]) == 0
    assert main(['segment', *pair, '--out', str(tmp_path / 'o2'), '--up', '1', '2', '3',
                 *rec]) == 0
    bag = _pitched_bag(tmp_path / 'bag')
    assert main(['segment', '--bag', str(bag), '--max-frames', '1', '--up', '1', '0', '0',
                 '--out', str(tmp_path / 'o3'), *rec]) == 0
    assert '--up is ignored with --bag' in capsys.readouterr().err
    assert len(seen) == 3
    np.testing.assert_allclose(up_of(seen[0]), NORMAL, atol=1e-3)  # the table, its largest plane
    np.testing.assert_allclose(up_of(seen[1]), np.array([1, 2, 3]) / np.sqrt(14), atol=1e-12)
    np.testing.assert_allclose(up_of(seen[2]), NORMAL, atol=1e-6)  # the pitched camera's pose


# --- bad input -------------------------------------------------------------------------------

def _eight_bit_depth(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    Image.fromarray((np.asarray(Image.open(d)) // 10).astype(np.uint8)).save(d)
    return [str(c), str(d), '--intrinsics', str(write_json(tmp / 'cam.json', PLAIN))]


def _rgb_depth(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    Image.open(c).save(d)
    return [str(c), str(d), '--intrinsics', str(write_json(tmp / 'cam.json', PLAIN))]


def _swapped(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    return [str(d), str(c), '--intrinsics', str(write_json(tmp / 'cam.json', PLAIN))]


def _sizes_differ(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    Image.open(c).crop((0, 0, W - 4, H)).save(c)
    return [str(c), str(d), '--intrinsics', str(write_json(tmp / 'cam.json', PLAIN))]


def _intrinsics_size(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    cam = write_json(tmp / 'cam.json', {**UCN, 'img_width': 640, 'img_height': 480})
    return [str(c), str(d), '--intrinsics', str(cam)]


def _bad_json(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    (tmp / 'cam.json').write_text('{"fx": 60, "fy": ', encoding='utf-8')
    return [str(c), str(d), '--intrinsics', str(tmp / 'cam.json')]


def _no_centre(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    cam = write_json(tmp / 'cam.json', {'fx': 60, 'fy': 60, 'width': W, 'height': H})
    return [str(c), str(d), '--intrinsics', str(cam)]


def _missing_color(tmp: Path) -> list[str]:
    _c, d, _ = write_pair(tmp, 'a')
    return [str(tmp / 'nope-color.png'), str(d), '--intrinsics',
            str(write_json(tmp / 'cam.json', PLAIN))]


def _missing_intrinsics(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    return [str(c), str(d), '--intrinsics', str(tmp / 'cam.json')]


def _no_intrinsics(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    return [str(c), str(d)]


def _odd_files(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    return [str(c), str(d), str(c), '--intrinsics', str(write_json(tmp / 'cam.json', PLAIN))]


def _empty_folder(tmp: Path) -> list[str]:
    (tmp / 'demo').mkdir()
    write_json(tmp / 'demo' / 'camera_params.json', UCN)
    Image.fromarray(render()[0]).save(tmp / 'demo' / 'picture.png')
    return [str(tmp / 'demo')]


def _folder_without_params(tmp: Path) -> list[str]:
    write_pair(tmp / 'demo', '000000')
    return [str(tmp / 'demo')]


def _truncated_second_depth(tmp: Path) -> list[str]:
    c0, d0, _ = write_pair(tmp, 'a')
    c1, d1, _ = write_pair(tmp, 'b')
    data = d1.read_bytes()
    d1.write_bytes(data[:len(data) // 2])  # the header is intact: found only when decoded
    return [str(c0), str(d0), str(c1), str(d1), '--intrinsics',
            str(write_json(tmp / 'cam.json', PLAIN))]


def _not_a_bag(tmp: Path) -> list[str]:
    (tmp / 'bag').mkdir()
    return ['--bag', str(tmp / 'bag')]


def _bag_and_files(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    return [str(c), str(d), '--bag', str(tmp)]


def _nothing(tmp: Path) -> list[str]:
    return []


def _good(tmp: Path) -> list[str]:
    c, d, _ = write_pair(tmp, 'a')
    return [str(c), str(d), '--intrinsics', str(write_json(tmp / 'cam.json', PLAIN))]


def _zero_up(tmp: Path) -> list[str]:
    return [*_good(tmp), '--up', '0', '0', '0']


def _bad_option(tmp: Path) -> list[str]:
    return [*_good(tmp), '--segmenter-option', 'no_such_option=1']


def _bad_depth_scale(tmp: Path) -> list[str]:
    return [*_good(tmp), '--depth-scale', '0']


BAD = {
    'eight-bit depth': (_eight_bit_depth, 'a-depth.png: a PNG image of mode L, not a 16-bit'),
    'rgb depth': (_rgb_depth, 'a-depth.png: a PNG image of mode RGB, not a 16-bit'),
    'swapped': (_swapped, 'a-depth.png: a 16-bit single-channel image, not colour'),
    'sizes differ': (_sizes_differ, 'depth is 64x48 px but colour'),
    'intrinsics size': (_intrinsics_size, 'the image is 64x48 px but intrinsics'),
    'bad json': (_bad_json, 'cam.json: not valid JSON'),
    'no centre': (_no_centre, "cam.json: no 'cx' or 'x_offset'"),
    'missing colour': (_missing_color, 'nope-color.png: no such file or directory'),
    'missing intrinsics': (_missing_intrinsics, 'cam.json: cannot be read'),
    'no intrinsics': (_no_intrinsics, 'COLOR DEPTH files need --intrinsics FILE'),
    'odd files': (_odd_files, '3 image files given: expected COLOR DEPTH pairs'),
    'empty folder': (_empty_folder, 'demo: no NNNNNN-color.png / NNNNNN-depth.png pairs'),
    'folder without params': (_folder_without_params, 'demo: no camera_params.json'),
    'truncated': (_truncated_second_depth, 'b-depth.png: cannot be decoded'),
    'not a bag': (_not_a_bag, 'bag: not a readable rosbag2 recording'),
    'bag and files': (_bag_and_files, 'not both'),
    'nothing': (_nothing, 'nothing to segment'),
    'zero up': (_zero_up, '--up must be 3 finite numbers, not all zero'),
    'bad option': (_bad_option, "Unknown classical segmenter options ['no_such_option']"),
    'bad depth scale': (_bad_depth_scale, '--depth-scale must be a positive number'),
}


@pytest.mark.parametrize('case', sorted(BAD))
def test_bad_input_is_one_error_line_exit_2_and_no_output(tmp_path, capsys, case):
    make, message = BAD[case]
    inputs = tmp_path / 'in'
    inputs.mkdir()
    argv = make(inputs)
    out = tmp_path / 'out'
    assert main(['segment', *argv, '--out', str(out), *SEG]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith('ERROR:')]
    assert len(err) == 1
    assert message in err[0]
    assert not out.exists()
    assert no_partial_output(tmp_path)


def test_an_existing_output_is_refused_before_any_input_is_read(tmp_path, capsys):
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'keep.txt').write_text('mine')
    assert main(['segment', str(tmp_path / 'missing-color.png'), str(tmp_path / 'd.png'),
                 '--out', str(out), *SEG]) == 2
    assert f'Output directory {out} exists' in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ['keep.txt']


def test_a_failure_on_a_later_frame_leaves_no_output(tmp_path, capsys, monkeypatch):
    class FailsOnSecond:
        name = 'fails_on_second'

        def segment(self, frame):
            if frame.index == 1:
                msg = 'frame 1 cannot be segmented'
                raise ConfigError(msg)
            return np.zeros(frame.depth.shape, dtype=np.int32)

    monkeypatch.setitem(SEGMENTERS, 'fails_on_second', lambda **_: FailsOnSecond())
    c0, d0, _ = write_pair(tmp_path, 'a')
    c1, d1, _ = write_pair(tmp_path, 'b')
    cam = write_json(tmp_path / 'cam.json', PLAIN)
    out = tmp_path / 'out'
    assert main(['segment', str(c0), str(d0), str(c1), str(d1), '--intrinsics', str(cam),
                 '--out', str(out), '--segmenter', 'fails_on_second', '--no-progress']) == 2
    captured = capsys.readouterr()
    assert captured.out.startswith('000000: 0 instances')
    assert 'ERROR: frame 1 cannot be segmented' in captured.err
    assert not out.exists()
    assert no_partial_output(tmp_path)


def test_the_installed_command_prints_one_error_line(tmp_path):
    cam = write_json(tmp_path / 'cam.json', PLAIN)
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'segment',
                           str(tmp_path / 'c.png'), str(tmp_path / 'd.png'), '--intrinsics',
                           str(cam), '--out', str(tmp_path / 'out')],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f'ERROR: {tmp_path / "c.png"}: no such file or directory; give existing COLOR DEPTH '
        'files or a folder']
