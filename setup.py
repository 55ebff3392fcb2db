"""Packaging of startracker_align (ament_python; also installable with plain pip)."""

from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'startracker_align'


def _files(pattern: str) -> list[str]:
    """Return the files matching ``pattern`` (relative to the package root), sorted."""
    return sorted(p for p in glob(pattern) if os.path.isfile(p))


share = os.path.join('share', package_name)

setup(
    name=package_name,
    version='0.1.0',
    # Only our own package trees: test/, bench/ and anything else at the top are never installed.
    # msg_adapters/ (ROS message <-> numpy) is a top-level package of its own, as the design
    # card lays it out.
    packages=find_packages(include=[package_name, package_name + '.*',
                                    'msg_adapters', 'msg_adapters.*']),
    package_data={
        package_name: ['py.typed'],
        'msg_adapters': ['py.typed'],
        f'{package_name}.core': ['data/*.csv', 'data/*.yaml', 'data/*/*.csv', 'data/*/*.yaml'],
    },
    data_files=[
        ('share/ament_index/resource_index/packages', [os.path.join('resource', package_name)]),
        (share, ['package.xml']),
        (os.path.join(share, 'config'), _files('config/*.yaml')),
        # the scenarios have one source, the package data the simulator loads; share/ gets a copy
        (os.path.join(share, 'config', 'scenarios'),
         _files(f'{package_name}/core/data/scenarios/*.yaml')),
        (os.path.join(share, 'launch'), _files('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='startracker_align maintainers',
    maintainer_email='startracker-align@example.org',
    description='Misalignment estimation between spacecraft star trackers from star pairs.',
    license='Apache-2.0',
    extras_require={'test': ['pytest'], 'cluster': ['distributed']},
    entry_points={
        'console_scripts': [
            'star_tracker_sim = startracker_align.nodes.star_tracker_sim:main',
            'alignment_node = startracker_align.nodes.alignment_node:main',
            'bag_record = startracker_align.nodes.bag_record:main',
            'bag_replay = startracker_align.nodes.bag_replay:main',
            'startracker-align = startracker_align.cli:main',
        ],
    },
)
