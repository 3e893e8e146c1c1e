"""The RF-Annotate node graph on a robot.

    ros2 launch rf_annotate_ros rf_annotate.launch.py                      # live M6e reader
    ros2 launch rf_annotate_ros rf_annotate.launch.py reader_source:=replay bag:=/path/to/bag

Each node reads its parameters from ``share/rf_annotate_ros/config/<node>.yaml``;
instance_registrar and matcher also read ``pipeline.yaml``, so that both use the same
pipeline settings. The arguments below override the most common ones; one differs from
the nodes' own default: ``segmenter_options`` segments frames taller than 240 rows at half
resolution (``rf-annotate annotate --segmenter-option max_rows=240`` gives the launched
graph's answer offline). The Fast DDS profile
shipped with the package (shared memory with 16 MiB segments, UDP on loopback only) is used
unless ``dds_profile:=''``: give the path of your own profile when nodes run on several
hosts.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

PACKAGE = 'rf_annotate_ros'


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory(PACKAGE), 'config')
    pipeline = os.path.join(config, 'pipeline.yaml')
    arg = LaunchConfiguration
    arguments = [
        DeclareLaunchArgument('reader_source', default_value='m6e',
                              description="rfid_reader source: 'm6e', 'llrp' or 'replay'"),
        DeclareLaunchArgument('port', default_value='/dev/ttyUSB0',
                              description='serial port of the M6e reader'),
        DeclareLaunchArgument('host', default_value='',
                              description='address of the LLRP reader, HOST or HOST:PORT'),
        DeclareLaunchArgument('bag', default_value='',
                              description='recording whose tag reads are replayed'),
        DeclareLaunchArgument('pose_type', default_value='odometry',
                              description="pose topic type: 'odometry' or 'pose_stamped'"),
        DeclareLaunchArgument('label_map', default_value='',
                              description='JSON/YAML file {EPC or prefix: class name}'),
        DeclareLaunchArgument('segmenter_options', default_value='{"max_rows": 240}',
                              description='instance_registrar pipeline.segmenter_options '
                                          '(JSON): the default segments frames taller than '
                                          '240 rows at half resolution, which keeps 640x480 '
                                          'at 15 Hz within 50 ms on two cores; {} for full '
                                          'resolution'),
        DeclareLaunchArgument('dds_profile',
                              default_value=os.path.join(config, 'fastdds_localhost.xml'),
                              description="Fast DDS profile; '' keeps the environment's"),
    ]
    profile = SetEnvironmentVariable(
        'FASTRTPS_DEFAULT_PROFILES_FILE', arg('dds_profile'),
        condition=IfCondition(PythonExpression(["'", arg('dds_profile'), "' != ''"])))
    nodes = [
        Node(package=PACKAGE, executable='rfid_reader', name='rfid_reader', output='screen',
             parameters=[os.path.join(config, 'rfid_reader.yaml'),
                         {'source': arg('reader_source'), 'port': arg('port'),
                          'host': arg('host'), 'bag': arg('bag')}]),
        Node(package=PACKAGE, executable='camera_pose_bridge', name='camera_pose_bridge',
             output='screen',
             parameters=[os.path.join(config, 'camera_pose_bridge.yaml'),
                         {'pose_type': arg('pose_type')}]),
        Node(package=PACKAGE, executable='instance_registrar', name='instance_registrar',
             output='screen',
             parameters=[pipeline, os.path.join(config, 'instance_registrar.yaml'),
                         {'pipeline.segmenter_options': arg('segmenter_options')}]),
        Node(package=PACKAGE, executable='matcher', name='matcher', output='screen',
             parameters=[pipeline, os.path.join(config, 'matcher.yaml'),
                         {'label_map': arg('label_map')}]),
    ]
    return LaunchDescription([*arguments, profile, *nodes])
