from glob import glob
from setuptools import find_packages, setup

package_name = 'flexarm_msgs_cfg'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    package_data={package_name: ['config/*.yaml', 'config/*.xml', 'config/scenarios/*.yaml', 'config/sensors/*.yaml']},
    data_files=[
        # ament index marker: makes the package discoverable (ros2 run, ament_index_python).
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # YAML configuration, installed under share/flexarm_msgs_cfg/config (found there via
        # ament_index_python); also shipped as package_data so it is found from the source tree.
        ('share/' + package_name + '/config', sorted(glob('flexarm_msgs_cfg/config/*.yaml')
                                                     + glob('flexarm_msgs_cfg/config/*.xml'))),
        ('share/' + package_name + '/config/scenarios',
         sorted(glob('flexarm_msgs_cfg/config/scenarios/*.yaml'))),
        ('share/' + package_name + '/config/sensors',
         sorted(glob('flexarm_msgs_cfg/config/sensors/*.yaml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='flexarm maintainers',
    maintainer_email='flexarm@example.com',
    description='Shared configuration (robot and scenario YAML), parameter loading, numerical kernels, topic contract and CDR codecs of the flexarm stack (its one custom message is in flexarm_msgs).',
    license='Apache-2.0',
    # Python dependencies are pinned in the repository's requirements.txt (installed by scripts/setup).
    entry_points={'console_scripts': []},
)
