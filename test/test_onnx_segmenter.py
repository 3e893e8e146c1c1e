"""Tests of the ONNX segmenter on tiny models built with the onnx package, run by onnxruntime.

The models compute fixed functions of their inputs, so every test has a known answer: bands of
the XYZ input's Z (depth) give embeddings, label maps or masks; a "colour code" model reads an
instance id painted into the red channel, which also checks UCN's colour pre-processing. The
end-to-end test paints the ground-truth ids of the shipped ``free`` recording into its colour
images and annotates the first frames through the whole pipeline.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from conftest import BAGS
from numpy.typing import NDArray
from onnx import TensorProto, helper, numpy_helper

from rf_annotate_core.errors import ConfigError, ModelError
from rf_annotate_core.segmentation import make_segmenter
from rf_annotate_core.segmentation import onnx as onx
from rf_annotate_core.types import CameraIntrinsics, RGBDFrame

H, W = 48, 64
INTR = CameraIntrinsics(fx=60.0, fy=60.0, cx=W / 2, cy=H / 2, width=W, height=H)
EDGES = (0.3, 0.6, 0.9)
"""Depth band edges (m): band 0 holds missing depth, bands 1, 2 objects, band 3 the table."""
CODE_STEP = 40
"""Colour-code models read instance id k from a red value of k * CODE_STEP."""
FAST = {'threads': 1}


# --- tiny models -----------------------------------------------------------------------------

def _tensor(name: str, channels: int | str, h: int | str, w: int | str,
            elem: int = TensorProto.FLOAT) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, elem, [1, channels, h, w])


def _const(name: str, value: Any, dtype: Any = np.float32) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


def _save(path: Path, nodes: list[onnx.NodeProto], inputs: list[onnx.ValueInfoProto],
          outputs: list[onnx.ValueInfoProto], inits: list[onnx.TensorProto]) -> Path:
    graph = helper.make_graph(nodes, path.stem, inputs, outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid('', 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _bands(xyz: str, z_channel: int = 2,
           ) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto], list[str]]:
    """Nodes making (1, 1, h, w) float one-hot planes band0..band3 of channel ``z_channel``
    (Z) of input ``xyz``."""
    nodes = [helper.make_node('Slice', [xyz, 'z_start', 'z_end', 'z_axis'], ['z'])]
    inits = [_const('z_start', [z_channel], np.int64),
             _const('z_end', [z_channel + 1], np.int64),
             _const('z_axis', [1], np.int64), _const('one', 1.0)]
    ge = []
    for i, edge in enumerate(EDGES):
        inits.append(_const(f'edge{i}', edge))
        nodes += [helper.make_node('GreaterOrEqual', ['z', f'edge{i}'], [f'ge{i}b']),
                  helper.make_node('Cast', [f'ge{i}b'], [f'ge{i}'], to=TensorProto.FLOAT)]
        ge.append(f'ge{i}')
    nodes.append(helper.make_node('Sub', ['one', ge[0]], ['band0']))
    for i in range(1, len(EDGES)):
        nodes.append(helper.make_node('Sub', [ge[i - 1], ge[i]], [f'band{i}']))
    nodes.append(helper.make_node('Identity', [ge[-1]], [f'band{len(EDGES)}']))
    return nodes, inits, [f'band{i}' for i in range(len(EDGES) + 1)]


def _use_colour(nodes: list[onnx.NodeProto], inits: list[onnx.TensorProto], image: str,
                target: str, out: str) -> None:
    """out = target + 0 * sum(image): the colour input feeds the graph without changing it."""
    inits.append(_const('zero', 0.0))
    nodes += [helper.make_node('ReduceSum', [image, 'sum_axes'], ['image_sum'], keepdims=1),
              helper.make_node('Mul', ['image_sum', 'zero'], ['image_zero']),
              helper.make_node('Add', [target, 'image_zero'], [out])]
    inits.append(_const('sum_axes', [1], np.int64))


def embedding_model(path: Path, *, names: Sequence[str] = ('image', 'xyz'),
                    size: tuple[int | str, int | str] = ('H', 'W'), channels: int = 3,
                    output: str = 'embeddings', nan: bool = False) -> Path:
    """Embeddings (1, 4, h, w): the one-hot Z band of every pixel (unit length)."""
    nodes, inits, planes = _bands(names[1])
    nodes.append(helper.make_node('Concat', planes, ['onehot'], axis=1))
    target = 'onehot'
    if nan:
        inits.append(_const('nan', math.nan))
        nodes.append(helper.make_node('Mul', ['onehot', 'nan'], ['onehot_nan']))
        target = 'onehot_nan'
    _use_colour(nodes, inits, names[0], target, output)
    inputs = [_tensor(names[0], 3, *size), _tensor(names[1], channels, *size)]
    return _save(path, nodes, inputs, [_tensor(output, 4, *size)], inits)


def label_model(path: Path, *, output: str = 'labels', rgbd: str = '') -> Path:
    """Labels (1, h, w) int64: 1 in band 1, 2 in band 2, 0 elsewhere, from an XYZ input (or
    from a 6-channel input named ``rgbd``, Z in channel 5)."""
    nodes, inits, _planes = _bands(rgbd, 5) if rgbd else _bands('xyz')
    inits.append(_const('two', 2.0))
    nodes += [helper.make_node('Mul', ['band2', 'two'], ['band2x2']),
              helper.make_node('Add', ['band1', 'band2x2'], ['label_f']),
              helper.make_node('Squeeze', ['label_f', 'sq_axes'], ['label_f3']),
              helper.make_node('Cast', ['label_f3'], [output], to=TensorProto.INT64)]
    inits.append(_const('sq_axes', [1], np.int64))
    outputs = [helper.make_tensor_value_info(output, TensorProto.INT64, [1, 'H', 'W'])]
    inputs = [_tensor(rgbd, 6, 'H', 'W')] if rgbd else [_tensor('xyz', 3, 'H', 'W')]
    return _save(path, nodes, inputs, outputs, inits)


def masks_model(path: Path, scores: Sequence[float], *, names: tuple[str, str] = (
        'masks', 'scores'), layout: str = 'nkhw') -> Path:
    """Masks of band 1, band 2 and bands 1 + 2, with constant ``scores``."""
    nodes, inits, _planes = _bands('depth')
    nodes += [helper.make_node('Add', ['band1', 'band2'], ['band12']),
              helper.make_node('Concat', ['band1', 'band2', 'band12'], ['stack'], axis=1)]
    if layout == 'k1hw':
        nodes.append(helper.make_node('Transpose', ['stack'], [names[0]], perm=[1, 0, 2, 3]))
        score_shape: list[int] = [3]
        mask_info = helper.make_tensor_value_info(names[0], TensorProto.FLOAT,
                                                  [3, 1, 'H', 'W'])
    else:
        nodes.append(helper.make_node('Identity', ['stack'], [names[0]]))
        score_shape = [1, 3]
        mask_info = _tensor(names[0], 3, 'H', 'W')
    inits.append(_const('score_values', np.reshape(scores, score_shape)))
    nodes.append(helper.make_node('Identity', ['score_values'], [names[1]]))
    score_info = helper.make_tensor_value_info(names[1], TensorProto.FLOAT, score_shape)
    return _save(path, nodes, [_tensor('depth', 3, 'H', 'W')], [mask_info, score_info], inits)


def colour_code_model(path: Path, *, size: tuple[int | str, int | str] = ('H', 'W')) -> Path:
    """Labels (1, h, w) int64 = round(red / CODE_STEP), undoing UCN's colour pre-processing."""
    red_bgr_index = 2
    mean_red = onx.PIXEL_MEANS_BGR[red_bgr_index]
    nodes = [helper.make_node('Slice', ['image', 'r_start', 'r_end', 'r_axis'], ['red_n']),
             helper.make_node('Add', ['red_n', 'mean_red'], ['red01']),
             helper.make_node('Mul', ['red01', 'scale'], ['code']),
             helper.make_node('Round', ['code'], ['code_r']),
             helper.make_node('Squeeze', ['code_r', 'sq_axes'], ['code_3']),
             helper.make_node('Cast', ['code_3'], ['label_map'], to=TensorProto.INT64)]
    inits = [_const('r_start', [red_bgr_index], np.int64),
             _const('r_end', [red_bgr_index + 1], np.int64), _const('r_axis', [1], np.int64),
             _const('mean_red', mean_red / 255.0), _const('scale', 255.0 / CODE_STEP),
             _const('sq_axes', [1], np.int64)]
    outputs = [helper.make_tensor_value_info('label_map', TensorProto.INT64, [1, *size])]
    return _save(path, nodes, [_tensor('image', 3, *size)], outputs, inits)


# --- frames ----------------------------------------------------------------------------------

def scene() -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int64]]:
    """Colour, depth (m) and ids of a frame: table (band 3), object 1 (band 1, larger), object
    2 (band 2); the blocks are aligned to 2 x 2 pixels so halving the size is exact."""
    ids = np.zeros((H, W), dtype=np.int64)
    ids[6:26, 8:34] = 1
    ids[28:42, 40:58] = 2
    depth = np.choose(ids, [1.2, 0.45, 0.75]).astype(np.float32)
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    return color, depth, ids


def frame(color: NDArray[np.uint8], depth: NDArray[np.float32], index: int = 0) -> RGBDFrame:
    return RGBDFrame(index=index, stamp_ns=index, color=color, depth=depth, intrinsics=INTR,
                     t_world_camera=np.eye(4), t_world_antenna=np.eye(4))


def same_partition(a: NDArray[np.integer], b: NDArray[np.integer]) -> bool:
    pairs = {(int(x), int(y)) for x, y in zip(a.ravel(), b.ravel())}
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


# --- output conventions ----------------------------------------------------------------------

def test_embedding_model_is_clustered_into_the_objects_with_the_table_as_background(tmp_path):
    seg = onx.make_onnx_segmenter(model=embedding_model(tmp_path / 'emb.onnx'), **FAST)
    color, depth, ids = scene()
    labels = seg.segment(frame(color, depth))
    assert seg.name == 'onnx'
    assert seg.output_kind == 'embeddings'
    assert labels.dtype == np.int32
    assert labels.shape == (H, W)
    assert np.array_equal(labels, ids)  # background = the largest cluster, then by size


def test_label_map_model_gives_its_labels_numbered_from_one(tmp_path):
    seg = onx.make_onnx_segmenter(model=label_model(tmp_path / 'labels.onnx'), **FAST)
    color, depth, ids = scene()
    depth[ids == 1] = 0.75  # object 1 moves to band 2: label 1 is then absent
    labels = seg.segment(frame(color, depth))
    assert seg.output_kind == 'labels'
    assert np.array_equal(labels, (ids > 0).astype(np.int32))


def test_masks_below_the_score_threshold_are_dropped_and_higher_scores_win(tmp_path):
    color, depth, ids = scene()
    model = masks_model(tmp_path / 'masks.onnx', scores=(0.9, 0.3, 0.7))
    seg = onx.make_onnx_segmenter(model=model, **FAST)
    assert seg.output_kind == 'masks'
    labels = seg.segment(frame(color, depth))
    assert same_partition(labels, ids)  # band 1 by mask 0 (0.9 beats 0.7), band 2 by mask 2
    seg = onx.make_onnx_segmenter(model=model, score_threshold=0.8, **FAST)
    assert np.array_equal(seg.segment(frame(color, depth)), (ids == 1).astype(np.int32))


def test_mask_rcnn_style_masks_with_unknown_names_work_when_output_is_masks(tmp_path):
    color, depth, ids = scene()
    model = masks_model(tmp_path / 'rcnn.onnx', scores=(0.2, 0.9, 0.95), names=('m', 's'),
                        layout='k1hw')
    with pytest.raises(ModelError, match=r'set output=embeddings\|labels\|masks'):
        onx.make_onnx_segmenter(model=model, **FAST)
    seg = onx.make_onnx_segmenter(model=model, output='masks', **FAST)
    labels = seg.segment(frame(color, depth))
    assert np.array_equal(labels, (ids > 0).astype(np.int32))  # mask 2 covers both bands


def test_a_single_six_channel_input_gets_colour_then_xyz(tmp_path):
    model = label_model(tmp_path / 'early.onnx', output='out', rgbd='input.1')
    seg = onx.make_onnx_segmenter(model=model, **FAST)
    assert seg.output_kind == 'labels'  # one integer output: a label map whatever its name
    color, depth, ids = scene()
    assert np.array_equal(seg.segment(frame(color, depth)), ids.astype(np.int32))


def test_colour_reaches_the_model_as_ucn_bgr_minus_pixel_means(tmp_path):
    seg = onx.make_onnx_segmenter(model=colour_code_model(tmp_path / 'code.onnx'), **FAST)
    _, depth, ids = scene()
    color = np.zeros((H, W, 3), dtype=np.uint8)
    color[..., 0] = (ids * CODE_STEP).astype(np.uint8)  # red (RGB order in the frame)
    color[..., 2] = 200  # blue: read instead of red if the channel order were wrong
    assert np.array_equal(seg.segment(frame(color, depth)), ids)


def test_ucn_colour_preprocessing_has_the_published_values():
    rgb = np.array([[[255, 0, 128]]], dtype=np.uint8)
    got = onx.ucn_color(rgb)
    expected = (np.array([128.0, 0.0, 255.0]) - np.array(onx.PIXEL_MEANS_BGR)) / 255.0
    assert got.shape == (3, 1, 1)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got[:, 0, 0], expected, atol=1e-6)


def test_instances_with_too_little_valid_depth_are_dropped(tmp_path):
    model = colour_code_model(tmp_path / 'code.onnx')
    _, depth, ids = scene()
    color = np.zeros((H, W, 3), dtype=np.uint8)
    color[..., 0] = (ids * CODE_STEP).astype(np.uint8)
    rows = np.arange(H)[:, None] % 10 < 3  # 30 % of every object's rows lose their depth
    depth[(ids == 2) & rows] = 0.0
    labels = onx.make_onnx_segmenter(model=model, **FAST).segment(frame(color, depth))
    assert np.array_equal(labels, (ids == 1).astype(np.int32))
    lenient = onx.make_onnx_segmenter(model=model, min_valid_depth=0.6, **FAST)
    assert np.array_equal(lenient.segment(frame(color, depth)), ids)


def test_a_fixed_size_model_gets_a_resized_frame_and_labels_come_back_full_size(tmp_path):
    model = embedding_model(tmp_path / 'small.onnx', size=(H // 2, W // 2))
    seg = onx.make_onnx_segmenter(model=model, **FAST)
    assert seg.input_size == (H // 2, W // 2)
    color, depth, ids = scene()
    assert np.array_equal(seg.segment(frame(color, depth)), ids)


def test_a_dynamic_size_model_takes_frames_of_any_size(tmp_path):
    seg = onx.make_onnx_segmenter(model=label_model(tmp_path / 'labels.onnx'), **FAST)
    assert seg.input_size is None
    color, depth, ids = scene()
    labels = seg.segment(frame(color[:30, :40], depth[:30, :40]))
    assert np.array_equal(labels, ids[:30, :40].astype(np.int32))


def test_the_registry_builds_it_by_name_with_the_cli_options(tmp_path):
    model = label_model(tmp_path / 'labels.onnx')
    seg = make_segmenter('onnx', model=str(model), threads=1)
    assert isinstance(seg, onx.OnnxSegmenter)
    assert seg.model_path == model


# --- input names and shapes ------------------------------------------------------------------

def test_unrecognised_input_names_raise_at_start_up_naming_the_expected_ones(tmp_path):
    model = embedding_model(tmp_path / 'names.onnx', names=('foo', 'bar'))
    with pytest.raises(ModelError, match=r"names\.onnx has inputs 'foo'.*image/rgb.*xyz/depth"):
        onx.make_onnx_segmenter(model=model, **FAST)


@pytest.mark.parametrize('mapping', [{'color': 'foo', 'xyz': 'bar'}, 'color=foo, xyz=bar'])
def test_an_explicit_input_mapping_binds_unrecognised_names(tmp_path, mapping):
    model = embedding_model(tmp_path / 'names.onnx', names=('foo', 'bar'))
    seg = onx.make_onnx_segmenter(model=model, inputs=mapping, **FAST)
    color, depth, ids = scene()
    assert np.array_equal(seg.segment(frame(color, depth)), ids)


def test_a_mapping_to_an_input_the_model_lacks_raises(tmp_path):
    model = embedding_model(tmp_path / 'emb.onnx')
    with pytest.raises(ModelError, match="no input named 'points'"):
        onx.make_onnx_segmenter(model=model, inputs={'xyz': 'points'}, **FAST)


def test_an_input_with_the_wrong_channel_count_raises_naming_the_expected_shape(tmp_path):
    model = embedding_model(tmp_path / 'four.onnx', channels=4)
    with pytest.raises(ModelError, match=r"input 'xyz' \(xyz\).*expected \[1, 3, H, W\]"):
        onx.make_onnx_segmenter(model=model, **FAST)


def test_inputs_of_different_fixed_sizes_raise(tmp_path):
    path = tmp_path / 'sizes.onnx'
    nodes = [helper.make_node('Identity', ['xyz'], ['embeddings'])]
    inputs = [_tensor('image', 3, 24, 32), _tensor('xyz', 3, 48, 64)]
    _save(path, nodes, inputs, [_tensor('embeddings', 3, 48, 64)], [])
    with pytest.raises(ModelError, match='inputs disagree on their size'):
        onx.make_onnx_segmenter(model=path, **FAST)


# --- bad models, providers, options ----------------------------------------------------------

def test_a_model_producing_nan_fails_at_start_up_not_on_the_first_frame(tmp_path):
    model = embedding_model(tmp_path / 'nan.onnx', nan=True)
    with pytest.raises(ModelError, match=r'nan\.onnx.*dry run.*NaN'):
        onx.make_onnx_segmenter(model=model, **FAST)
    seg = onx.make_onnx_segmenter(model=model, dry_run=False, **FAST)
    color, depth, _ = scene()
    with pytest.raises(ModelError, match=r'on frame 0: got NaN'):
        seg.segment(frame(color, depth))


def test_a_missing_model_file_raises_naming_the_path_and_the_option(tmp_path):
    with pytest.raises(ModelError, match=r'missing\.onnx does not exist.*--model PATH'):
        onx.make_onnx_segmenter(model=tmp_path / 'missing.onnx')


def test_a_file_that_is_not_onnx_raises_a_model_error(tmp_path):
    path = tmp_path / 'broken.onnx'
    path.write_bytes(b'not a model')
    with pytest.raises(ModelError, match=r'Cannot load ONNX model .*broken\.onnx'):
        onx.make_onnx_segmenter(model=path)


def test_asking_for_cuda_without_it_raises_naming_what_is_available(tmp_path, monkeypatch):
    import onnxruntime

    monkeypatch.setattr(onnxruntime, 'get_available_providers',
                        lambda: ['AzureExecutionProvider', 'CPUExecutionProvider'])
    with pytest.raises(ModelError, match='offers only AzureExecutionProvider, CPUExecutionProv'):
        onx.make_onnx_segmenter(model=label_model(tmp_path / 'labels.onnx'), providers='cuda')


def test_providers_prefer_cuda_when_offered_and_fall_back_to_the_cpu():
    with_cuda = ['TensorrtExecutionProvider', onx.CUDA, onx.CPU]
    assert onx.select_providers('auto', with_cuda) == [onx.CUDA, onx.CPU]
    assert onx.select_providers('cuda', with_cuda) == [onx.CUDA, onx.CPU]
    assert onx.select_providers('cpu', with_cuda) == [onx.CPU]
    assert onx.select_providers('auto', [onx.CPU]) == [onx.CPU]


def test_the_default_providers_run_on_this_machine(tmp_path):
    seg = onx.make_onnx_segmenter(model=label_model(tmp_path / 'labels.onnx'))
    assert seg.providers[-1] == onx.CPU


@pytest.mark.parametrize(('options', 'match'), [
    ({}, 'needs a model'),
    ({'model': None}, 'needs a model'),
    ({'model': 'm.onnx', 'outputs': 'x'}, r"Unknown onnx segmenter options \['outputs'\]"),
    ({'model': 'm.onnx', 'output': 'boxes'}, 'output must be one of auto, embeddings'),
    ({'model': 'm.onnx', 'providers': 'tpu'}, 'providers must be one of auto, cpu, cuda'),
    ({'model': 'm.onnx', 'inputs': {'rgb': 'image'}}, 'inputs role must be one of color'),
    ({'model': 'm.onnx', 'inputs': 'color:image'}, 'must read like "color=image,xyz=depth"'),
    ({'model': 'm.onnx', 'min_valid_depth': 1.5}, r'min_valid_depth must be in \[0, 1\]'),
    ({'model': 'm.onnx', 'kappa': -1.0}, 'kappa must be > 0'),
])
def test_bad_options_raise_config_errors_before_the_model_is_read(options, match):
    with pytest.raises(ConfigError, match=match):
        onx.make_onnx_segmenter(**options)


def test_outputs_of_no_known_convention_raise_naming_them(tmp_path):
    path = tmp_path / 'two.onnx'
    nodes = [helper.make_node('Identity', ['xyz'], ['a']), helper.make_node('Identity', ['xyz'],
                                                                            ['b'])]
    outputs = [_tensor('a', 3, 'H', 'W'), _tensor('b', 3, 'H', 'W')]
    _save(path, nodes, [_tensor('xyz', 3, 'H', 'W')], outputs, [])
    with pytest.raises(ModelError, match=r"outputs 'a' \[1, 3, 'H', 'W'\].*cannot tell"):
        onx.make_onnx_segmenter(model=path, **FAST)


def test_a_label_output_of_the_wrong_rank_fails_the_dry_run(tmp_path):
    path = tmp_path / 'rank.onnx'
    nodes = [helper.make_node('Identity', ['xyz'], ['labels'])]
    _save(path, nodes, [_tensor('xyz', 3, 8, 8)], [_tensor('labels', 3, 8, 8)], [])
    with pytest.raises(ModelError, match=r"'labels' on the start-up dry run.*got shape \(1, 3, 8"):
        onx.make_onnx_segmenter(model=path, **FAST)


# --- the whole pipeline on a shipped recording -----------------------------------------------

FRAMES = 60
"""Frames of ``bags/free`` annotated end to end (4 s of its 8 s)."""


def _painted_copy(src: Path, dst: Path, frames: int) -> None:
    """Copy the first ``frames`` colour frames of ``src`` (and everything up to them) into
    ``dst``, with the ground-truth id k of every pixel painted as red k * CODE_STEP."""
    from rosbags.rosbag2 import Reader, Writer

    from rf_annotate_core.ground_truth import load_ground_truth
    from rf_annotate_core.typestore import typestore

    gt = load_ground_truth(src)
    last = int(gt.frame_stamps_ns[frames - 1])
    store = typestore()
    with Reader(src) as reader, Writer(dst, version=9) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store,
                                             offered_qos_profiles=c.ext.offered_qos_profiles)
                 for c in reader.connections}
        color = next(c for c in reader.connections if c.topic.endswith('color/image_raw'))
        for conn, stamp, raw in reader.messages():
            if stamp > last + 100_000_000:
                break
            if conn.id == color.id:
                msg = store.deserialize_cdr(raw, conn.msgtype)
                header_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                if header_ns > last:
                    continue
                rgb = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3).copy()
                rgb[..., 0] = gt.mask_at(header_ns) * CODE_STEP
                msg.data = rgb.ravel()
                raw = store.serialize_cdr(msg, conn.msgtype)
            writer.write(conns[conn.id], stamp, raw)


@pytest.mark.slow
@pytest.mark.filterwarnings('ignore::DeprecationWarning:pycocotools.*')
def test_annotate_with_the_onnx_segmenter_reproduces_the_free_scene(tmp_path):
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO

    from rf_annotate_core import evaluation as ev
    from rf_annotate_core.annotate import AnnotateOptions, annotate_bag
    from rf_annotate_core.ground_truth import load_ground_truth
    from rf_annotate_core.pipeline import PipelineConfig

    bag = tmp_path / 'free_painted'
    _painted_copy(BAGS / 'free', bag, FRAMES)
    model = colour_code_model(tmp_path / 'code.onnx')
    # min_valid_depth 0: the simulated D435 loses over 20 % of the depth of object 4 beside
    # object 1 in some frames, and the ground truth keeps those pixels
    options = {'model': str(model), 'threads': 1, 'min_valid_depth': 0.0}
    config = PipelineConfig(segmenter='onnx', segmenter_options=options)
    out = tmp_path / 'out'
    summary = annotate_bag(bag, out, config,
                           AnnotateOptions(progress=False, overlays=False, report=False))
    assert summary.frames == FRAMES
    coco = COCO(str(out / 'annotations.json'))
    assert len(coco.getImgIds()) == FRAMES
    anns = coco.loadAnns(coco.getAnnIds())
    assert anns
    for ann in anns[::25]:
        assert mask_utils.decode(ann['segmentation']).sum() == ann['area']
    score = ev.evaluate_scene(out, load_ground_truth(BAGS / 'free'), bag=bag)
    assert score.frames == FRAMES
    assert score.instance_recall == 1.0
    assert score.matching_precision == 1.0
    assert score.mask.f >= 0.99
