from setuptools import find_packages, setup

package_name = 'opted_sim'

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
    description='Render-free batched driving simulator: scenes (model, WOMD loader, procedural generator), vectorized simulation, metrics and camera renderer.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim = opted_sim.ros.sim_node:main',
        ],
    },
)
