from setuptools import find_packages, setup

package_name = 'opted_control'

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
    description='Plan-tracking control: the MPC that turns waypoint plans into commands, the vehicle models it predicts with, closed-loop tracking, its benchmark and the controller node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'controller = opted_control.ros.controller_node:main',
        ],
    },
)
