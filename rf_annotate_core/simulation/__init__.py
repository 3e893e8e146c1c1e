"""Tagged-scene simulator: RGB-D + pose + RFID recordings with ground truth.

``simulate_scene(SceneConfig(...))`` lays out objects and tags, moves the hand-held rig and
simulates the reader; ``write_recording(scene_or_config, out_path)`` renders the frames and
writes a rosbag2 recording that follows the input contract, with ground truth inside.
"""

from rf_annotate_core.simulation.recording import (
    RecordingSummary,
    render_frames,
    scene_ground_truth,
    write_recording,
)
from rf_annotate_core.simulation.render import (
    ColorConfig,
    DepthNoiseConfig,
    RenderedFrame,
    Renderer,
)
from rf_annotate_core.simulation.rfid import ReaderConfig, phase_model, read_probability
from rf_annotate_core.simulation.scene import CLUTTER_LEVELS, LayoutConfig, SimObject
from rf_annotate_core.simulation.sequence import Scene, SceneConfig, simulate_scene
from rf_annotate_core.simulation.trajectory import PathConfig, Rig

__all__ = [
    'CLUTTER_LEVELS',
    'ColorConfig',
    'DepthNoiseConfig',
    'LayoutConfig',
    'PathConfig',
    'ReaderConfig',
    'RecordingSummary',
    'RenderedFrame',
    'Renderer',
    'Rig',
    'Scene',
    'SceneConfig',
    'SimObject',
    'phase_model',
    'read_probability',
    'render_frames',
    'scene_ground_truth',
    'simulate_scene',
    'write_recording',
]
