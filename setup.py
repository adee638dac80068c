from glob import glob

from setuptools import find_packages, setup

package_name = 'imu_bridge'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='imu_bridge developers',
    maintainer_email='imu-bridge@example.com',
    description='ESP32 IMU (serial or MQTT JSON) to sensor_msgs/Imu, as a lifecycle node.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'lifecycle_node = imu_bridge.lifecycle_node:main',
            'fake_esp32 = imu_bridge.simulator:main',
        ],
    },
)
