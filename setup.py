"""ament_python package `rf_annotate_ros`; installs rf_annotate_core and rf_annotate_ros."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'rf_annotate_ros'
HERE = Path(__file__).resolve().parent


def _files(folder: str, pattern: str) -> list[str]:
    return sorted(str(p.relative_to(HERE)) for p in (HERE / folder).glob(pattern))


setup(
    name=PACKAGE,
    version='0.1.0',
    description='RFID-supervised pixel-wise image annotation for robots (RF-Annotate).',
    long_description=(HERE / 'README.md').read_text(encoding='utf-8'),
    long_description_content_type='text/markdown',
    license='Apache-2.0',
    python_requires='>=3.10',
    packages=find_packages(include=['rf_annotate_core', 'rf_annotate_core.*',
                                    'rf_annotate_ros', 'rf_annotate_ros.*']),
    package_data={'rf_annotate_ros': ['config/*.yaml', 'config/*.xml', 'launch/*.py']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/launch', _files('rf_annotate_ros/launch', '*.launch.py')),
        ('share/' + PACKAGE + '/config', _files('rf_annotate_ros/config', '*')),
        ('share/' + PACKAGE + '/msg_defs/msg', _files('msg_defs/msg', '*.msg')),
    ],
    install_requires=[
        'numpy>=1.26,<3',
        'scipy>=1.11',
        'open3d>=0.18',
        'onnxruntime>=1.17',
        'rosbags>=0.10.4',
        'mcap>=1.1',
        'pyserial>=3.5',
        'sllurp>=3.0.5,<3.1',
        'pycocotools>=2.0.7',
        'matplotlib>=3.7',
        'pillow>=10',
        'tqdm>=4.66',
        'pyyaml>=6',
    ],
    extras_require={
        'dev': [
            'pytest>=8',
            'pytest-timeout>=2.2',
            'hypothesis>=6.100',
            'onnx>=1.15',
            'mcap-ros2-support>=0.5',
            'ruff>=0.5',
            'mypy>=1.10',
        ],
        # batch annotation on a Ray cluster (`rf-annotate batch --engine ray`)
        'fleet': ['ray>=2.9'],
    },
    zip_safe=True,
    maintainer='RF-Annotate developers',
    maintainer_email='dev@rf-annotate.org',
    entry_points={
        'console_scripts': [
            'rf-annotate = rf_annotate_core.cli:main',
            'rfid_reader = rf_annotate_ros.rfid_reader:main',
            'camera_pose_bridge = rf_annotate_ros.camera_pose_bridge:main',
            'instance_registrar = rf_annotate_ros.instance_registrar:main',
            'matcher = rf_annotate_ros.matcher:main',
        ],
    },
)
