from setuptools import find_packages, setup

package_name = 'opted_teacher'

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
    description='Privileged driving teacher: attention policy, PPO training and the Lambda labelling function.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'label_server = opted_teacher.ros.label_server:main',
        ],
    },
)
