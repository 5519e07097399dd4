from glob import glob

from setuptools import find_packages, setup

package_name = 'intersection_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='tmaml maintainers',
    maintainer_email='maintainers@tmaml-intersection.org',
    description='Unprotected-left-turn intersection simulator and its ROS 2 node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_node = intersection_sim.nodes.sim_node:main',
        ],
    },
)
