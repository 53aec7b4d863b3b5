from setuptools import find_packages, setup

package_name = 'opted_common'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='OPTED-ROS developers',
    maintainer_email='opted-ros@example.com',
    description='The project\'s common library: atomic writes, repository paths, run folders, self-contained checkpoints, CSV logs, timing, the numba cache, and ROS helpers (parameters from config dataclasses, node lifecycle, network settings, stamp pairing and QoS, vehicle-state messages).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [],
    },
)
