"""Packaging of startracker_align (ament_python; also installable with plain pip)."""

from glob import glob
import os

from setuptools import Extension, find_packages, setup

package_name = 'startracker_align'


def _files(pattern: str) -> list[str]:
    """Return the files matching ``pattern`` (relative to the package root), sorted."""
    return sorted(p for p in glob(pattern) if os.path.isfile(p))


share = os.path.join('share', package_name)

# The compiled kernels of the core (docs/architecture.md, "Compiled kernels"): one C file each,
# core/csrc/_<name>.c -> startracker_align.core._<name>; they need only Python.h (the buffer
# protocol, no numpy headers), so pip and colcon build them with the system compiler. No
# -ffast-math and no implicit contraction into fused multiply-adds (-ffp-contract=off: GCC's
# ISO mode does not contract, clang's does unless told; the kernels call fma() where they mean
# it): IEEE arithmetic in the written order, so the results do not depend on the optimisation
# level. -O3 rather than -O2: the same bits (test_process_pinned, the kernels' equivalence
# tests), ~5 % less time in the kernels (48-51 against 52.5 µs an exposure, in-process,
# alternated, 2026-12-16; below the noise of a whole `process` run).
# msg_adapters/csrc/_<name>.c -> msg_adapters._<name> likewise (the compiled reader of the
# serialized tracker messages), with the same flags and the core's kernel_common.h.
_CSRC = os.path.join(package_name, 'core', 'csrc')
_MSG_CSRC = os.path.join('msg_adapters', 'csrc')
_FLAGS = ['-O3', '-std=c99', '-fno-fast-math', '-ffp-contract=off', '-Wall']
_HEADERS = _files(os.path.join(_CSRC, '*.h')) + _files(os.path.join(_MSG_CSRC, '*.h'))
kernels = [
    Extension(f'{package}.{os.path.splitext(os.path.basename(src))[0]}', [src],
              include_dirs=[_CSRC, _MSG_CSRC], depends=_HEADERS, extra_compile_args=_FLAGS)
    for package, csrc in ((f'{package_name}.core', _CSRC), ('msg_adapters', _MSG_CSRC))
    for src in _files(os.path.join(csrc, '_*.c'))
]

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
    ext_modules=kernels,
    python_requires='>=3.10',
    install_requires=['setuptools'],
    zip_safe=False,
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
