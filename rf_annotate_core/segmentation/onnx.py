"""Instance segmentation by an ONNX model run with onnxruntime (``--segmenter onnx``).

The segmenter feeds a model the way UCN (Xiang et al., CoRL 2020), the network the paper uses,
is fed, and turns any of three common output conventions into an ``(H, W)`` int32 label image.

Inputs (NCHW float32, batch 1), matched to the model's input names (case-insensitive):

- ``color`` (names ``image``, ``rgb``, ``color``, ``colour``, ``image_color``, ``bgr``,
  ``rgb_image``, ``color_image``): the colour image as BGR, divided by 255, minus UCN's pixel
  means (102.9801, 115.9465, 122.7717) / 255 in BGR order, no division by a std; (1, 3, H, W).
- ``xyz`` (names ``xyz``, ``depth``, ``xyz_image``, ``points``, ``point_cloud``, ``cloud``,
  ``depth_xyz``): the depth back-projected into camera-frame X, Y, Z (m), zero where depth is
  missing (:func:`~rf_annotate_core.geometry.xyz_image`); (1, 3, H, W).
- ``rgbd`` (names ``rgbd``, ``rgb_d``, ``rgbxyz``; also a model's only input when it has
  6 channels): the two above concatenated along the channels, colour first; (1, 6, H, W).

A model takes colour, XYZ or both (UCN has colour-only, depth-only and RGB-D variants). Other
input names need the ``inputs`` option, a mapping ``{role: input name}`` (or the string
``'color=image,xyz=depth'``). When the model fixes H and W the frame is resized to them
(colour bilinear, XYZ nearest) and the labels are resized back (nearest); dynamic H and W
take the frame as it is.

Outputs (``output='auto'`` tells them apart by name, then by rank and type):

- ``embeddings`` (1, C, h, w) float, per-pixel unit vectors (names ``embeddings``,
  ``embedding``, ``features``, ``feature``, ``emb``): clustered as UCN does with the cosine mean
  shift of :mod:`rf_annotate_core.segmentation.meanshift`; the largest cluster is the background;
- ``labels`` (1, h, w) or (1, 1, h, w) of integers, 0 = background (names ``labels``,
  ``label``, ``label_map``, ``segmentation``, ``instances``, ``instance_labels``);
- ``masks`` (1, K, h, w) with ``scores`` (1, K), or (K, 1, h, w) / (K, h, w) with (K,) as
  Mask R-CNN exports give (names ``masks``, ``mask``, ``instance_masks`` and ``scores``,
  ``score``, ``confidence``, ``confidences``, ``mask_scores``): masks scoring at least
  ``score_threshold`` are kept, a pixel belongs to a mask above ``mask_threshold`` (boolean
  masks as they are) and the higher score wins where masks overlap.

Whatever the convention, instances with less than ``min_valid_depth`` (80 %, as UCN) of their
pixels on valid depth are dropped, and the rest are numbered 1..N.

Everything that can be wrong with the model is found when the segmenter is built, not on the
first frame: a missing or unreadable file, input names or shapes that fit no role, a provider
that is not there, outputs of no known convention, and (with a dry run on an all-zero input of
the model's input shape, or 480x640 where it is dynamic) outputs of the wrong shape or holding
NaN. Each raises :class:`~rf_annotate_core.errors.ModelError` naming the model and what was
expected.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError, ModelError
from rf_annotate_core.geometry import xyz_image
from rf_annotate_core.segmentation.base import LabelImage, register_segmenter
from rf_annotate_core.segmentation.meanshift import MeanShiftConfig, cluster_embeddings
from rf_annotate_core.types import RGBDFrame

log = logging.getLogger(__name__)

PIXEL_MEANS_BGR = (102.9801, 115.9465, 122.7717)
"""UCN's pixel means (0-255) in B, G, R order, subtracted after division by 255."""

DYNAMIC_DRY_RUN_SIZE = (480, 640)
"""(H, W) of the dry run for a model whose input height or width is dynamic (UCN's size)."""

INPUT_NAMES: dict[str, tuple[str, ...]] = {
    'color': ('image', 'rgb', 'color', 'colour', 'image_color', 'bgr', 'rgb_image',
              'color_image'),
    'xyz': ('xyz', 'depth', 'xyz_image', 'points', 'point_cloud', 'cloud', 'depth_xyz'),
    'rgbd': ('rgbd', 'rgb_d', 'rgbxyz'),
}
"""Input names recognised for each role (compared case-insensitively)."""

ROLE_CHANNELS = {'color': 3, 'xyz': 3, 'rgbd': 6}

OUTPUT_NAMES: dict[str, tuple[str, ...]] = {
    'embeddings': ('embeddings', 'embedding', 'features', 'feature', 'emb'),
    'labels': ('labels', 'label', 'label_map', 'segmentation', 'instances', 'instance_labels'),
    'masks': ('masks', 'mask', 'instance_masks'),
    'scores': ('scores', 'score', 'confidence', 'confidences', 'mask_scores'),
}
"""Output names recognised for each convention (compared case-insensitively)."""

OUTPUT_KINDS = ('auto', 'embeddings', 'labels', 'masks')
PROVIDER_CHOICES = ('auto', 'cpu', 'cuda')
CPU = 'CPUExecutionProvider'
CUDA = 'CUDAExecutionProvider'


@dataclass(frozen=True)
class OnnxConfig:
    """Options of the ONNX segmenter (``make_segmenter('onnx', model=..., ...)``).

    Attributes:
        model: Path of the ``.onnx`` file.
        output: Output convention: ``auto`` (detected), ``embeddings``, ``labels`` or
            ``masks``.
        providers: ``auto`` (CUDA when onnxruntime offers it, else CPU), ``cpu`` or ``cuda``
            (an error at start-up when CUDA is not available).
        inputs: (role, model input name) pairs, roles ``color``, ``xyz``, ``rgbd``, for inputs
            whose names are not recognised (a mapping or ``'color=image,xyz=depth'`` is
            accepted too); the other inputs are matched by name.
        score_threshold: Masks convention: masks scoring less are dropped.
        mask_threshold: Masks convention: a pixel is in a mask where its value is above this.
        min_valid_depth: Instances with a smaller share of pixels on valid depth are dropped
            (UCN: 0.8).
        dry_run: Run the model once on zeros at start-up to check its outputs.
        threads: onnxruntime intra-op threads; 0 lets onnxruntime choose.
        meanshift: Clustering of embeddings (UCN's settings).
    """

    model: str
    output: str = 'auto'
    providers: str = 'auto'
    inputs: tuple[tuple[str, str], ...] = ()
    score_threshold: float = 0.5
    mask_threshold: float = 0.5
    min_valid_depth: float = 0.8
    dry_run: bool = True
    threads: int = 0
    meanshift: MeanShiftConfig = field(default_factory=MeanShiftConfig)

    def __post_init__(self) -> None:
        if not str(self.model):
            msg = 'The onnx segmenter needs a model: pass --model PATH (segmenter_options.model)'
            raise ConfigError(msg)
        _check_choice('output', self.output, OUTPUT_KINDS)
        _check_choice('providers', self.providers, PROVIDER_CHOICES)
        object.__setattr__(self, 'inputs', _parse_inputs(self.inputs))
        for role, _name in self.inputs:
            _check_choice('inputs role', role, tuple(INPUT_NAMES))
        if not 0.0 <= self.min_valid_depth <= 1.0:
            msg = ('onnx segmenter option min_valid_depth must be in [0, 1], got '
                   f'{self.min_valid_depth!r}')
            raise ConfigError(msg)
        for name in ('score_threshold', 'mask_threshold'):
            if not np.isfinite(getattr(self, name)):
                msg = f'onnx segmenter option {name} must be finite, got {getattr(self, name)!r}'
                raise ConfigError(msg)
        if not isinstance(self.dry_run, bool) or self.threads < 0:
            msg = ('onnx segmenter options dry_run must be true or false and threads >= 0, got '
                   f'dry_run={self.dry_run!r}, threads={self.threads!r}')
            raise ConfigError(msg)


@dataclass(frozen=True)
class _Input:
    name: str
    role: str
    height: int | None
    width: int | None


@dataclass(frozen=True)
class _Outputs:
    kind: str
    main: str
    scores: str | None = None


class OnnxSegmenter:
    """Segmenter running an ONNX model (see the module docstring for the contract)."""

    name = 'onnx'

    def __init__(self, config: OnnxConfig) -> None:
        self.config = config
        self.model_path = _existing_model(config.model)
        self._session = _open_session(self.model_path, config)
        self.providers: tuple[str, ...] = tuple(self._session.get_providers())
        self._inputs = _bind_inputs(self._session.get_inputs(), dict(config.inputs),
                                    self.model_path)
        self.input_size = _fixed_size(self._inputs, self.model_path)
        self._outputs = _detect_outputs(self._session.get_outputs(), config.output,
                                        self.model_path)
        if config.dry_run:
            self._dry_run()
        log.info('onnx segmenter: %s, inputs %s, %s output, providers %s', self.model_path,
                 {i.role: i.name for i in self._inputs}, self._outputs.kind, self.providers)

    @property
    def output_kind(self) -> str:
        """The output convention in use: ``embeddings``, ``labels`` or ``masks``."""
        return self._outputs.kind

    def segment(self, frame: RGBDFrame) -> LabelImage:
        """(H, W) int32 instance labels of ``frame`` (0 = background).

        Raises:
            ConfigError: Colour and depth of the frame differ in size.
            ModelError: The model fails on the frame or returns NaN or ill-shaped outputs.
        """
        color = np.asarray(frame.color)
        depth = np.asarray(frame.depth, dtype=np.float32)
        if depth.ndim != 2 or color.shape != (*depth.shape, 3):
            msg = (f'Frame {frame.index}: colour {color.shape} and depth {depth.shape} must be '
                   '(H, W, 3) and (H, W) of the same size')
            raise ConfigError(msg)
        size = self.input_size or (depth.shape[0], depth.shape[1])
        feeds = self._feeds(color, xyz_image(depth, frame.intrinsics), size)
        labels = self._decode(self._run(feeds, f'frame {frame.index}'), f'frame {frame.index}')
        labels = _resize_nearest(labels, depth.shape)
        valid = np.isfinite(depth) & (depth > 0)
        return _drop_invalid_depth(labels, valid, self.config.min_valid_depth)

    def _feeds(self, color: NDArray[np.uint8], xyz: NDArray[np.float32], size: tuple[int, int],
               ) -> dict[str, NDArray[np.float32]]:
        """(1, C, h, w) model inputs of an (H, W, 3) RGB image and its (H, W, 3) XYZ image."""
        roles = {i.role for i in self._inputs}
        planes: dict[str, NDArray[np.float32]] = {}
        if roles & {'color', 'rgbd'}:
            planes['color'] = ucn_color(_resize_bilinear(color, size))
        if roles & {'xyz', 'rgbd'}:
            planes['xyz'] = np.ascontiguousarray(_resize_nearest(xyz, size).transpose(2, 0, 1))
        if 'rgbd' in roles:
            planes['rgbd'] = np.concatenate([planes['color'], planes['xyz']])
        return {i.name: planes[i.role][None] for i in self._inputs}

    def _run(self, feeds: Mapping[str, NDArray[np.float32]], where: str,
             ) -> dict[str, NDArray[Any]]:
        names = [self._outputs.main] + ([self._outputs.scores] if self._outputs.scores else [])
        try:
            values = self._session.run(names, dict(feeds))
        except Exception as err:  # onnxruntime raises its own exception types
            shapes = {k: v.shape for k, v in feeds.items()}
            msg = f'ONNX model {self.model_path} failed on {where} with inputs {shapes}: {err}'
            raise ModelError(msg) from err
        return dict(zip(names, (np.asarray(v) for v in values)))

    def _decode(self, out: Mapping[str, NDArray[Any]], where: str) -> LabelImage:
        main = out[self._outputs.main]
        if self._outputs.kind == 'embeddings':
            return _labels_from_embeddings(main, self._outputs.main, self.model_path, where,
                                           self.config.meanshift)
        if self._outputs.kind == 'labels':
            return _labels_from_label_map(main, self._outputs.main, self.model_path, where)
        scores_name = self._outputs.scores or ''
        return _labels_from_masks(main, out[scores_name], (self._outputs.main, scores_name),
                                  self.model_path, where, self.config)

    def _dry_run(self) -> None:
        size = self.input_size or DYNAMIC_DRY_RUN_SIZE
        feeds = {i.name: np.zeros((1, ROLE_CHANNELS[i.role], *size), dtype=np.float32)
                 for i in self._inputs}
        where = f'the start-up dry run (all-zero inputs of {size[0]}x{size[1]} pixels)'
        out = self._run(feeds, where)
        for name, value in out.items():
            _require_finite(value, self.model_path, name, where)
        self._decode(out, where)


def ucn_color(color: NDArray[np.uint8]) -> NDArray[np.float32]:
    """UCN's colour pre-processing of an (H, W, 3) RGB uint8 image.

    Returns:
        (3, H, W) float32: B, G, R divided by 255 minus :data:`PIXEL_MEANS_BGR` / 255.
    """
    rgb = np.asarray(color)
    out = np.empty((3, *rgb.shape[:2]), dtype=np.float32)
    for b, mean in enumerate(PIXEL_MEANS_BGR):
        np.subtract(rgb[..., 2 - b], np.float32(mean), out=out[b], dtype=np.float32)
    out *= np.float32(1.0 / 255.0)
    return out


def select_providers(request: str, available: Sequence[str]) -> list[str]:
    """onnxruntime execution providers for ``providers`` = ``request``, in priority order.

    Args:
        request: ``auto``, ``cpu`` or ``cuda``.
        available: What ``onnxruntime.get_available_providers()`` lists.

    Raises:
        ModelError: ``cuda`` was asked for and onnxruntime does not offer it.
    """
    if request == 'cpu':
        return [CPU]
    if CUDA in available:
        return [CUDA, CPU]
    if request == 'cuda':
        msg = (f'providers="cuda" needs {CUDA}, but this onnxruntime offers only '
               f'{", ".join(available) or "none"}; install onnxruntime-gpu matching the CUDA '
               'version of this machine, or use providers="auto" or "cpu"')
        raise ModelError(msg)
    return [CPU]


def make_onnx_segmenter(**options: Any) -> OnnxSegmenter:
    """Build the ONNX segmenter from keyword options (what ``make_segmenter('onnx')`` calls).

    Accepts the fields of :class:`OnnxConfig` and, flat, those of
    :class:`~rf_annotate_core.segmentation.meanshift.MeanShiftConfig` (``kappa``,
    ``num_seeds``, ...);
    ``inputs`` may be a mapping or a string ``'color=image,xyz=depth'``.

    Raises:
        ConfigError: An option is unknown or out of range, or ``model`` is missing.
        ModelError: The model cannot be used (see :class:`OnnxSegmenter`).
    """
    shift_keys = {f.name for f in fields(MeanShiftConfig)}
    own_keys = {f.name for f in fields(OnnxConfig)} - {'meanshift'}
    unknown = sorted(set(options) - shift_keys - own_keys)
    if unknown:
        msg = (f'Unknown onnx segmenter options {unknown}; known options: '
               f'{", ".join(sorted(own_keys | shift_keys))}')
        raise ConfigError(msg)
    if options.get('model') in (None, ''):
        msg = 'The onnx segmenter needs a model: pass --model PATH (segmenter_options.model)'
        raise ConfigError(msg)
    shift = MeanShiftConfig(**{k: v for k, v in options.items() if k in shift_keys})
    own = {k: v for k, v in options.items() if k in own_keys}
    own['model'] = str(own['model'])
    return OnnxSegmenter(OnnxConfig(**own, meanshift=shift))


# --- start-up checks ------------------------------------------------------------------------

def _check_choice(what: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        msg = f'onnx segmenter option {what} must be one of {", ".join(choices)}; got {value!r}'
        raise ConfigError(msg)


def _parse_inputs(value: object) -> tuple[tuple[str, str], ...]:
    if value is None or value == '':
        return ()
    if isinstance(value, str):
        pairs = [item.split('=', 1) for item in value.split(',') if item.strip()]
        if any(len(p) != 2 for p in pairs):
            msg = f'onnx segmenter option inputs {value!r} must read like "color=image,xyz=depth"'
            raise ConfigError(msg)
        return tuple((k.strip(), v.strip()) for k, v in pairs)
    if isinstance(value, Mapping):
        return tuple((str(k), str(v)) for k, v in value.items())
    if isinstance(value, Sequence):
        return tuple((str(k), str(v)) for k, v in value)
    msg = f'onnx segmenter option inputs must map roles to input names, got {value!r}'
    raise ConfigError(msg)


def _existing_model(path: str) -> Path:
    p = Path(path).expanduser()
    if not p.is_file():
        what = 'is a directory, not a file' if p.is_dir() else 'does not exist'
        msg = (f'ONNX model {p} {what}; pass the exported .onnx file with --model PATH '
               '(docs/segmentation.md shows how to export UCN)')
        raise ModelError(msg)
    return p


def _open_session(path: Path, config: OnnxConfig) -> Any:
    import onnxruntime as ort

    providers = select_providers(config.providers, ort.get_available_providers())
    options = ort.SessionOptions()
    if config.threads:
        options.intra_op_num_threads = config.threads
        options.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(str(path), sess_options=options, providers=providers)
    except Exception as err:  # onnxruntime raises its own exception types
        msg = f'Cannot load ONNX model {path}: {err}'
        raise ModelError(msg) from err
    if config.providers == 'cuda' and CUDA not in session.get_providers():
        msg = (f'ONNX model {path}: {CUDA} is installed but did not start (session providers '
               f'{session.get_providers()}); check that the CUDA and cuDNN libraries '
               'onnxruntime-gpu needs are installed, or use providers="cpu"')
        raise ModelError(msg)
    return session


def _shape(arg: Any) -> tuple[int | str | None, ...]:
    return tuple(d if isinstance(d, int) or d is None else str(d) for d in arg.shape)


def _fixed(dim: int | str | None) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


def _describe(args: Sequence[Any]) -> str:
    return ', '.join(f'{a.name!r} {list(_shape(a))} {a.type}' for a in args)


def _role_of(name: str, explicit: Mapping[str, str]) -> str | None:
    for role, given in explicit.items():
        if given == name:
            return role
    low = name.lower()
    return next((role for role, names in INPUT_NAMES.items() if low in names), None)


def _bind_inputs(args: Sequence[Any], explicit: Mapping[str, str], model: Path,
                 ) -> tuple[_Input, ...]:
    """Match every model input to a role and check its shape and type."""
    names = [a.name for a in args]
    missing = sorted(set(explicit.values()) - set(names))
    if missing:
        msg = (f'ONNX model {model} has no input named {", ".join(map(repr, missing))}; its '
               f'inputs are {_describe(args)}; fix the inputs option')
        raise ModelError(msg)
    roles = {a.name: _role_of(a.name, explicit) for a in args}
    if len(args) == 1 and roles[args[0].name] is None and not explicit:
        roles[args[0].name] = 'rgbd' if _shape(args[0])[1:2] == (6,) else None
    unknown = [n for n in names if roles[n] is None]
    taken = [r for r in roles.values() if r is not None]
    if unknown or not args or len(set(taken)) != len(taken):
        msg = (f'ONNX model {model} has inputs {_describe(args)}; expected colour and/or XYZ '
               f'inputs named {"/".join(INPUT_NAMES["color"])} and '
               f'{"/".join(INPUT_NAMES["xyz"])} (or one 6-channel {"/".join(INPUT_NAMES["rgbd"])}'
               ' input), each (1, C, H, W) float32; name them with the inputs option, e.g. '
               f'inputs={{"color": "{names[0] if names else "image"}", "xyz": "..."}}')
        raise ModelError(msg)
    return tuple(_checked_input(a, roles[a.name] or '', model) for a in args)


def _checked_input(arg: Any, role: str, model: Path) -> _Input:
    shape = _shape(arg)
    channels = ROLE_CHANNELS[role]
    ok = (len(shape) == 4 and _fixed(shape[0]) in (None, 1)
          and _fixed(shape[1]) in (None, channels) and arg.type == 'tensor(float)')
    if not ok:
        msg = (f'ONNX model {model}: input {arg.name!r} ({role}) is {list(shape)} {arg.type}; '
               f'expected [1, {channels}, H, W] tensor(float) (NCHW float32, batch 1)')
        raise ModelError(msg)
    return _Input(arg.name, role, _fixed(shape[2]), _fixed(shape[3]))


def _fixed_size(inputs: Sequence[_Input], model: Path) -> tuple[int, int] | None:
    """(H, W) the model fixes, or None where height or width is dynamic."""
    sizes = {(i.height, i.width) for i in inputs}
    if len(sizes) > 1:
        each = {i.name: (i.height, i.width) for i in inputs}
        msg = f'ONNX model {model}: inputs disagree on their size {each}; they must share H and W'
        raise ModelError(msg)
    h, w = sizes.pop()
    return (h, w) if h is not None and w is not None else None


def _named(args: Sequence[Any], kind: str) -> list[Any]:
    return [a for a in args if a.name.lower() in OUTPUT_NAMES[kind]]


def _detect_outputs(args: Sequence[Any], requested: str, model: Path) -> _Outputs:
    """Choose the output convention and the output tensors that carry it."""
    kind = requested if requested != 'auto' else _auto_kind(args)
    if kind == 'masks':
        masks = _named(args, 'masks') or [a for a in args if len(_shape(a)) in (3, 4)]
        scores = _named(args, 'scores') or [a for a in args if len(_shape(a)) in (1, 2)]
        if len(masks) == 1 and len(scores) == 1:
            return _Outputs('masks', masks[0].name, scores[0].name)
    elif kind == 'embeddings':
        found = _named(args, 'embeddings') or [
            a for a in args if len(_shape(a)) == 4 and 'float' in a.type]
        if len(found) == 1:
            return _Outputs('embeddings', found[0].name)
    elif kind == 'labels':
        found = _named(args, 'labels') or [a for a in args if len(_shape(a)) in (3, 4)]
        if len(found) == 1:
            return _Outputs('labels', found[0].name)
    what = 'its output convention' if kind == 'unknown' else f'which outputs carry the {kind}'
    msg = (f'ONNX model {model} has outputs {_describe(args)}; cannot tell {what}: expected '
           'embeddings [1, C, H, W], labels [1, H, W] or masks [1, K, H, W] with scores [1, K] '
           '(see docs/segmentation.md); name them so or set output=embeddings|labels|masks')
    raise ModelError(msg)


def _auto_kind(args: Sequence[Any]) -> str:
    if _named(args, 'masks') and _named(args, 'scores'):
        return 'masks'
    for kind in ('embeddings', 'labels'):
        if _named(args, kind):
            return kind
    if len(args) == 1:
        shape, typ = _shape(args[0]), args[0].type
        if len(shape) == 3 or 'int' in typ or (len(shape) == 4 and shape[1] == 1):
            return 'labels'
        if len(shape) == 4 and 'float' in typ:
            return 'embeddings'
    return 'unknown'


# --- output decoding --------------------------------------------------------------------------

def _bad_output(model: Path, name: str, where: str, got: str, expected: str) -> ModelError:
    return ModelError(f'ONNX model {model}: output {name!r} on {where}: got {got}; expected '
                      f'{expected}')


def _require_finite(x: NDArray[Any], model: Path, name: str, where: str) -> None:
    if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
        bad = int(np.count_nonzero(~np.isfinite(x)))
        raise _bad_output(model, name, where, f'{bad} NaN or infinite values of {x.size}',
                          'finite values (is the exported graph or are its weights broken?)')


def _labels_from_embeddings(emb: NDArray[Any], name: str, model: Path, where: str,
                            config: MeanShiftConfig) -> LabelImage:
    if emb.ndim != 4 or emb.shape[0] != 1 or emb.shape[1] < 2:
        raise _bad_output(model, name, where, f'shape {emb.shape}',
                          'embeddings [1, C, H, W] with C >= 2 (for one channel, output=labels)')
    try:
        return cluster_embeddings(emb[0], config=config)
    except ValueError:
        raise _bad_output(model, name, where, 'NaN or infinite values',
                          'finite embeddings (is the exported graph or are its weights broken?)',
                          ) from None


def _labels_from_label_map(labels: NDArray[Any], name: str, model: Path, where: str,
                           ) -> LabelImage:
    lab = labels[:, 0] if labels.ndim == 4 and labels.shape[1] == 1 else labels
    if lab.ndim != 3 or lab.shape[0] != 1:
        raise _bad_output(model, name, where, f'shape {labels.shape}',
                          'a label map [1, H, W] or [1, 1, H, W]')
    _require_finite(lab, model, name, where)
    ids = np.rint(lab[0]).astype(np.int64) if lab.dtype.kind == 'f' else lab[0].astype(np.int64)
    return _relabel(np.where(ids > 0, ids, 0))


def _labels_from_masks(masks: NDArray[Any], scores: NDArray[Any], names: tuple[str, str],
                       model: Path, where: str, config: OnnxConfig) -> LabelImage:
    m, s = _mask_stack(masks, scores, names, model, where)
    _require_finite(m, model, names[0], where)
    _require_finite(s, model, names[1], where)
    inside = m if m.dtype == np.bool_ else m > config.mask_threshold
    out = np.zeros(m.shape[1:], dtype=np.int32)
    kept = [k for k in np.argsort(s, kind='stable') if s[k] >= config.score_threshold]
    for label, k in enumerate(kept, start=1):
        out[inside[k]] = label
    return _relabel(out)


def _mask_stack(masks: NDArray[Any], scores: NDArray[Any], names: tuple[str, str], model: Path,
                where: str) -> tuple[NDArray[Any], NDArray[Any]]:
    """(K, h, w) masks and (K,) scores from either masks layout."""
    if scores.ndim == 2 and masks.ndim == 4 and scores.shape[0] == masks.shape[0] == 1:
        m, s = masks[0], scores[0]
    elif scores.ndim == 1 and masks.ndim == 4 and masks.shape[1] == 1:
        m, s = masks[:, 0], scores
    elif scores.ndim == 1 and masks.ndim == 3:
        m, s = masks, scores
    else:
        m, s = masks, scores.reshape(-1)
    if m.ndim != 3 or m.shape[0] != s.shape[0]:
        raise _bad_output(model, '/'.join(names), where,
                          f'shapes {masks.shape} and {scores.shape}',
                          'masks [1, K, H, W] with scores [1, K], or [K, 1, H, W] with [K]')
    return m, s.astype(np.float64)


# --- images ---------------------------------------------------------------------------------

def _resize_nearest(image: NDArray[Any], size: tuple[int, int]) -> NDArray[Any]:
    """``image`` (H, W[, C]) resized to ``size`` (h, w) by nearest pixel centres."""
    h, w = image.shape[:2]
    if (h, w) == tuple(size):
        return image
    rows = np.minimum(((np.arange(size[0]) + 0.5) * h / size[0]).astype(np.intp), h - 1)
    cols = np.minimum(((np.arange(size[1]) + 0.5) * w / size[1]).astype(np.intp), w - 1)
    return image[rows[:, None], cols[None, :]]


def _resize_bilinear(color: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 colour resized to ``size`` (h, w), bilinear."""
    if color.shape[:2] == tuple(size):
        return color
    from PIL import Image

    resized = Image.fromarray(np.ascontiguousarray(color, dtype=np.uint8)).resize(
        (size[1], size[0]), Image.Resampling.BILINEAR)
    return np.asarray(resized)


def _drop_invalid_depth(labels: LabelImage, valid: NDArray[np.bool_], min_fraction: float,
                        ) -> LabelImage:
    """Instances with less than ``min_fraction`` of their pixels on valid depth become 0."""
    n = int(labels.max())
    if n == 0:
        return labels.astype(np.int32)
    area = np.bincount(labels.ravel(), minlength=n + 1)
    good = np.bincount(labels[valid], minlength=n + 1)
    keep = (good >= min_fraction * area) & (area > 0)
    keep[0] = False
    if keep[1:].all():
        return labels.astype(np.int32, copy=False)
    lut = (np.cumsum(keep) * keep).astype(np.int32)
    return lut[labels]


def _relabel(labels: NDArray[np.integer]) -> LabelImage:
    """Non-negative labels renumbered 1..N in increasing order of their value (0 stays 0)."""
    top = int(labels.max()) if labels.size else 0
    if top <= 0:
        return np.zeros(labels.shape, dtype=np.int32)
    if top > 4 * labels.size:
        values, inverse = np.unique(labels, return_inverse=True)
        lut = (np.cumsum(values > 0) * (values > 0)).astype(np.int32)
        return lut[inverse].reshape(labels.shape)
    present = np.bincount(labels.ravel(), minlength=top + 1) > 0
    present[0] = False
    lut = (np.cumsum(present) * present).astype(np.int32)
    return lut[labels]


register_segmenter('onnx', make_onnx_segmenter)
