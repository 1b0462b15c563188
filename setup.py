"""ament_python package i2p_rec_ros: the rclpy node, the pure-Python core and the message tools."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'i2p_rec_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    package_data={'i2p_rec_core': ['data/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*')),
        ('share/' + package_name + '/launch', glob('launch/*')),
    ],
    python_requires='>=3.11',
    install_requires=[
        'setuptools',
        'torch==2.13.0',
        'numpy>=1.26,<3',
        'opencv-python-headless>=4.9',
        'rosbags>=0.11,<0.12',
        'rosbags-image>=0.10,<0.11',
        'faiss-cpu>=1.8',
        # a map served to a fleet from one Milvus (i2p_rec_core/retrieval/milvus.py); milvus-lite is the embedded
        # engine behind a file URI (one machine, the tests), a server URI needs nothing more
        'pymilvus>=3.0,<4',
        'milvus-lite>=3.2,<4',
        # build-map --engine ray (i2p_rec_core/jobs/ray_build.py): a map's scans described on many cores/machines
        'ray>=2.40,<3',
        'tqdm>=4.66',
        'matplotlib>=3.8',
        'PyYAML>=6',
        # the query path: the describer's networks run by onnxruntime (exported with onnx), BLAS held to the
        # query's threads (i2p_rec_core/model/runtime.py, Localizer)
        'onnx>=1.16',
        'onnxruntime>=1.18',
        'threadpoolctl>=3.1',
    ],
    extras_require={
        # ROS 2 Jazzy's rclpy and message packages from PyPI, for a machine without a ROS install (the Makefile
        # installs them); with a ROS install (colcon build, apt), rclpy and the messages come from it instead.
        'ros-pip': [
            'ros-jazzy-rclpy[fastrtps]==7.1.6',
            'ros-jazzy-common-interfaces==5.3.6',
        ],
        'test': [
            'pytest>=8',
            'pytest-xdist>=3.6',
            'ruff>=0.6',
            'import-linter>=2.1,<3',
            'colcon-core>=0.17',
            'colcon-ros>=0.5',
            'colcon-python-setup-py>=0.2',
            'onnx>=1.16',
            'onnxruntime>=1.18',
        ],
        'onnx': ['onnxruntime>=1.18'],
    },
    zip_safe=True,
    maintainer='i2p_rec developers',
    maintainer_email='i2p-rec@example.com',
    description='I2P-Rec: camera images recognised on LiDAR point-cloud maps through BEV projections.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'i2p-rec = i2p_rec_core.jobs.cli:main',
            'place_node = i2p_rec_ros.place_node:main',
        ],
    },
)
