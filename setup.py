from glob import glob

from setuptools import setup

package_name = 'excavator_control'

setup(
    name=package_name,
    version='0.1.0',
    packages=['excavator_control', 'excavator_control.core', 'excavator_control.messages',
              'excavator_control.sim', 'excavator_control.analysis', 'excavator_control.nodes',
              'excavator_control.tools', 'excavator_plant'],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
        ('share/' + package_name + '/urdf', glob('urdf/*.urdf')),
        ('share/' + package_name + '/foxglove', glob('foxglove/*.json')),
    ],
    package_data={'excavator_control.nodes': ['live_page/*.html']},
    install_requires=['setuptools', 'numpy', 'pyyaml', 'rosbags', 'mcap>=1.6,<2', 'matplotlib',
                      'tqdm', 'numba', 'dask[distributed]', 'foxglove-sdk'],
    zip_safe=True,
    maintainer='excavator_control maintainers',
    maintainer_email='maintainers@excavator-control.invalid',
    description='Adaptive and classical sliding-mode control of an excavator arm (ROS 2 Jazzy)',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'excavator = excavator_control.tools.cli:console',
            'planner = excavator_control.nodes.planner:main',
            'controller = excavator_control.nodes.controller:main',
            'plant = excavator_plant.node:main',
            'recorder = excavator_control.nodes.recorder:main',
        ],
    },
)
