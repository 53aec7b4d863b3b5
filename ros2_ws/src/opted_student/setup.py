from setuptools import find_packages, setup

package_name = 'opted_student'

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
    description='Camera-based driving students and their behaviour-cloning pre-training.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'student = opted_student.ros.student_node:main',
        ],
    },
)
