"""The compiled kernels: built and active in this install, and the one switch to the numpy
references (``core/kernels.py``). Equivalence of each kernel with its reference is tested next
to it (``test_kernel_<name>.py``)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from startracker_align.core import kernels


@pytest.mark.parametrize('name', kernels.KERNEL_NAMES)
def test_every_kernel_is_built_and_active_in_this_install(name: str) -> None:
    # `make test` installs the package (editable: build_ext in place); a kernel that silently
    # fell back to numpy would pass every equivalence test and lose the speed
    if os.environ.get(kernels.ENV_VAR, '').strip().lower() == 'reference':
        pytest.skip(f'{kernels.ENV_VAR}=reference selects the numpy references')
    assert kernels.get(name) is not None, kernels.status()[name]
    assert kernels.status()[name] == 'compiled'


def test_reference_only_switches_every_kernel_off_and_restores_it() -> None:
    before = {name: kernels.get(name) for name in kernels.KERNEL_NAMES}
    with kernels.reference_only():
        assert all(kernels.get(name) is None for name in kernels.KERNEL_NAMES)
        assert not kernels.all_compiled()
        assert all(s.startswith('reference') for s in kernels.status().values())
    assert {name: kernels.get(name) for name in kernels.KERNEL_NAMES} == before


def _status_in_subprocess(value: str) -> subprocess.CompletedProcess[str]:
    code = ('from startracker_align.core import kernels; '
            'print(sorted(set(s.split()[0] for s in kernels.status().values())))')
    env = dict(os.environ, **{kernels.ENV_VAR: value})
    return subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                          text=True, timeout=120)


def test_environment_variable_selects_the_references() -> None:
    done = _status_in_subprocess('reference')
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['reference']"


def test_environment_variable_with_a_wrong_value_fails_at_import_with_a_clear_error() -> None:
    done = _status_in_subprocess('fast')
    assert done.returncode != 0
    assert "STARTRACKER_ALIGN_KERNELS must be 'compiled' or 'reference', got 'fast'" in \
        done.stderr


def test_reference_only_of_one_kernel_leaves_the_others_compiled() -> None:
    before = {name: kernels.get(name) for name in kernels.KERNEL_NAMES}
    with kernels.reference_only('mvee_c'):
        assert kernels.get('mvee_c') is None
        assert {n: kernels.get(n) for n in kernels.KERNEL_NAMES if n != 'mvee_c'} == \
            {n: m for n, m in before.items() if n != 'mvee_c'}
    assert {name: kernels.get(name) for name in kernels.KERNEL_NAMES} == before


def test_reference_only_of_an_unknown_kernel_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"unknown kernels \['fast_c'\]"):
        with kernels.reference_only('fast_c'):
            pass


def test_the_wire_kernel_is_imported_at_its_first_use_only() -> None:
    # the core knows msg_adapters._wire_c by name: importing the core, or a reference_only block
    # over every kernel, imports neither it nor msg_adapters (nor ROS); the first get() does
    code = ('import sys; from startracker_align.core import kernels; '
            "a = 'msg_adapters' in sys.modules; "
            'ctx = kernels.reference_only(); ctx.__enter__(); '
            "b = kernels.get('wire_c') is None; ctx.__exit__(None, None, None); "
            "c = 'msg_adapters' in sys.modules; "
            "m = kernels.get('wire_c'); "
            "print(a, b, c, m.__name__, 'msg_adapters._wire_c' in sys.modules, "
            "kernels.status()['wire_c'])")
    env = dict(os.environ)
    env.pop(kernels.ENV_VAR, None)
    done = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ['False', 'True', 'False', 'msg_adapters._wire_c', 'True',
                                   'compiled']


def test_the_wire_kernel_is_named_by_module_and_known_to_the_switch() -> None:
    assert kernels.KERNEL_MODULES['wire_c'] == 'msg_adapters._wire_c'
    assert set(kernels.KERNEL_NAMES) == set(kernels.KERNEL_MODULES)
    assert {'pairs_c', 'polytope_c', 'mvee_c', 'attitude_c', 'exposure_c', 'wire_c'} == \
        set(kernels.KERNEL_NAMES)
