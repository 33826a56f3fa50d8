"""ament_python set-up for rangereg_ros."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'rangereg_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='rangereg_ros developers',
    maintainer_email='dev@rangereg.invalid',
    description='Range-scan registration (ICP variants, nonrigid motion) for ROS 2.',
    license='BSD-3-Clause',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'rangereg = rangereg_ros.cli.main:main',
            'scan_aligner = rangereg_ros.ros.scan_aligner:main',
            'play = rangereg_ros.cli.main:play_main',
            'odometry = rangereg_ros.cli.main:odometry_main',
        ],
    },
)
