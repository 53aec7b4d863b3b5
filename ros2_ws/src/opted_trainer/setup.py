from setuptools import find_packages, setup

package_name = 'opted_trainer'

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
    description='OPTED closed-loop fine-tuning: FIFO buffer, losses, baselines, experiments, bag capture and replay, and the graph launcher.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'demo = opted_trainer.ros.demo_graph:main',
            'graph = opted_trainer.ros.graph:main',
            'recorder = opted_trainer.ros.recorder:main',
            'trainer = opted_trainer.ros.trainer_node:main',
        ],
    },
)
