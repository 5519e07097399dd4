from glob import glob

from setuptools import find_packages, setup

package_name = 'tmaml_planner'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={package_name: ['checkpoints/*.pt', 'checkpoints/*.json']},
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
    description='Planner, trainer and evaluation for the unprotected left turn.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'planner_node = tmaml_planner.nodes.planner_node:main',
            'echo_node = tmaml_planner.nodes.echo_node:main',
            'trainer_node = tmaml_planner.nodes.trainer_node:main',
            'train = tmaml_planner.cli.train:main',
            'bag_eval = tmaml_planner.cli.bag_eval:main',
            'bag_info = tmaml_planner.cli.bag_info:main',
            'launch_stack = tmaml_planner.cli.launcher:main',
            'planner_policy = tmaml_planner.nodes.planner_policy:main',
            'topic_rate = tmaml_planner.nodes.topic_rate:main',
            'trigger = tmaml_planner.nodes.trigger:main',
        ],
    },
)
