"""Tagged-scene simulator: RGB-D + pose + RFID recordings with ground truth.

``simulate_scene(SceneConfig(...))`` lays out objects and tags, moves the hand-held rig and
simulates the reader; ``write_recording(scene_or_config, out_path)`` renders the frames and
writes a rosbag2 recording that follows the input contract, with ground truth inside.

``SceneConfig.appearance`` is ``textured`` by default: printed packaging (``artwork``),
bowls, mugs and bottles (``shapes``), a furnished room and the depth faults of dark and
glossy surfaces (``render.DepthFaultConfig``); ``plain`` reproduces the flat-coloured
cuboids and cylinders the simulator drew before, byte for byte.
"""

from rf_annotate_core.simulation.artwork import Artwork, ArtworkConfig
from rf_annotate_core.simulation.recording import (
    RecordingSummary,
    render_frames,
    scene_ground_truth,
    write_recording,
)
from rf_annotate_core.simulation.render import (
    ColorConfig,
    DepthFaultConfig,
    DepthNoiseConfig,
    RenderedFrame,
    Renderer,
    TexturedLook,
)
from rf_annotate_core.simulation.rfid import ReaderConfig, phase_model, read_probability
from rf_annotate_core.simulation.scene import CLUTTER_LEVELS, LayoutConfig, SimObject
from rf_annotate_core.simulation.sequence import (
    APPEARANCES,
    Scene,
    SceneConfig,
    simulate_scene,
)
from rf_annotate_core.simulation.shapes import ShapeConfig, revolve
from rf_annotate_core.simulation.trajectory import PathConfig, Rig

__all__ = [
    'APPEARANCES',
    'CLUTTER_LEVELS',
    'Artwork',
    'ArtworkConfig',
    'ColorConfig',
    'DepthFaultConfig',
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
    'ShapeConfig',
    'SimObject',
    'TexturedLook',
    'phase_model',
    'read_probability',
    'render_frames',
    'revolve',
    'scene_ground_truth',
    'simulate_scene',
    'write_recording',
]
