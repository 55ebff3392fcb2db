"""The compiled kernels of the core and the switch to their numpy references.

Some hot leaves of the per-exposure pipeline have a C implementation (``core/csrc/_<name>.c``,
built by ``setup.py`` into the extension module ``startracker_align.core._<name>``; see
``docs/architecture.md``, "Compiled kernels"). The numpy implementation next to each call site
stays the reference: it is what the kernel is tested against (property tests on random
inputs), what runs when the extension is not built, and what a reader checks the equations in.

One core kernel chains others: ``exposure_c`` (``core/csrc/_exposure_c.c``) is the hybrid
estimator's usual exposure in one call (``HybridEstimator._update_one_call``), the computations
of ``pairs_c``, ``polytope_c`` and ``mvee_c`` (their ``*_impl.h`` headers, shared by both
modules) without the Python between them; its reference is the multi-call path of those
kernels (``reference_only("exposure_c")``), which it reproduces bit for bit, and it is used only
while they are active.

One kernel lives outside the core: ``wire_c`` (``msg_adapters/csrc/_wire_c.c``, module
``msg_adapters._wire_c``, the compiled reader of the serialized tracker messages). The core
knows only its module *name* (:data:`KERNEL_MODULES`) and imports it lazily, at the first
:func:`get`, :func:`status` or :func:`all_compiled` that asks for it: importing the core never
imports ``msg_adapters`` or ROS (without ROS that kernel reports ``reference (not built: ...)``,
the import of ``msg_adapters`` failing).

Backend choice, one place:

* default: ``compiled`` for every kernel whose extension imports, ``reference`` for the others
  (:func:`status` says which and why; the alignment node reports it in its start-up log);
* ``STARTRACKER_ALIGN_KERNELS=reference`` in the environment: numpy everywhere (debugging,
  the side-by-side benchmarks);
* :func:`reference_only` (a context manager): numpy inside the block, for every kernel or the
  named ones (tests compare the two paths in one process).

Call sites ask :func:`get` for the module (``None``: use the reference) once per call; the cost
is one dictionary lookup.
"""

from __future__ import annotations

from collections.abc import Iterator
import contextlib
import enum
import importlib
import os
from types import ModuleType

ENV_VAR: str = "STARTRACKER_ALIGN_KERNELS"
"""Environment variable: ``reference`` forces the numpy references (else ``compiled``)."""

_CORE_KERNELS = ("pairs_c", "polytope_c", "mvee_c", "attitude_c", "exposure_c")
KERNEL_MODULES: dict[str, str] = {
    **{name: f"{__package__}._{name}" for name in _CORE_KERNELS},
    "wire_c": "msg_adapters._wire_c",
}
"""The compiled kernels: name -> extension module (imported by name, never statically)."""

KERNEL_NAMES: tuple[str, ...] = tuple(KERNEL_MODULES)
"""The compiled kernels the switch controls, core and ``msg_adapters`` alike."""

#: Kernels outside the core package, imported at their first use (they import ROS).
_LAZY: frozenset[str] = frozenset(
    name for name, module in KERNEL_MODULES.items() if not module.startswith(f"{__package__}."))


class KernelBackend(enum.Enum):
    """Which implementation of a kernel runs."""

    COMPILED = "compiled"
    REFERENCE = "reference"


def _requested_backend() -> KernelBackend:
    value = os.environ.get(ENV_VAR, KernelBackend.COMPILED.value).strip().lower()
    try:
        return KernelBackend(value)
    except ValueError:
        raise ValueError(
            f"{ENV_VAR} must be 'compiled' or 'reference', got {value!r}") from None


def _load(name: str) -> tuple[ModuleType | None, str]:
    try:
        return importlib.import_module(KERNEL_MODULES[name]), "built"
    except ImportError as exc:          # not built (a source checkout without build_ext)
        return None, f"not built ({exc})"


_REQUESTED: KernelBackend = _requested_backend()
_LOADED: dict[str, tuple[ModuleType | None, str]] = {
    name: _load(name) for name in KERNEL_NAMES if name not in _LAZY}


def _loaded(name: str) -> tuple[ModuleType | None, str]:
    """``(module or None, why)`` of kernel ``name``, a lazy one imported now if not yet."""
    if name not in _LOADED:
        _LOADED[name] = _load(name)
    return _LOADED[name]


class _Active(dict[str, "ModuleType | None"]):
    """Kernel name -> the module in use or ``None`` (the reference). A lazy kernel absent
    from it is loaded at its first lookup (``__missing__``: the lookup of a present name costs
    what a dictionary's does) and activated as the process's backend selects."""

    def __missing__(self, name: str) -> ModuleType | None:
        if name not in _LAZY:
            raise KeyError(name)
        module = _loaded(name)[0] if _REQUESTED is KernelBackend.COMPILED else None
        self[name] = module
        return module


_ACTIVE: _Active = _Active()


def _activate(backend: KernelBackend) -> None:
    for name in KERNEL_NAMES:
        if name not in _LAZY:
            module = _LOADED[name][0]
            _ACTIVE[name] = module if backend is KernelBackend.COMPILED else None


_activate(_REQUESTED)


def get(name: str) -> ModuleType | None:
    """The compiled module of kernel ``name`` when it is built and enabled, else ``None``
    (``wire_c`` is imported at its first call: see the module docstring)."""
    return _ACTIVE[name]


def status() -> dict[str, str]:
    """``{kernel: 'compiled' | 'reference (why)'}`` of the running process, every kernel of
    :data:`KERNEL_NAMES` (the lazy ``wire_c`` is imported here if it was not yet)."""
    out: dict[str, str] = {}
    for name in KERNEL_NAMES:
        active = _ACTIVE[name]
        module, why = _loaded(name)
        if active is not None:
            out[name] = KernelBackend.COMPILED.value
        elif module is None:
            out[name] = f"{KernelBackend.REFERENCE.value} ({why})"
        else:
            out[name] = f"{KernelBackend.REFERENCE.value} (selected)"
    return out


def all_compiled() -> bool:
    """Whether every kernel of :data:`KERNEL_NAMES` runs compiled (``wire_c`` included, imported
    here if it was not yet)."""
    return all(_ACTIVE[name] is not None for name in KERNEL_NAMES)


@contextlib.contextmanager
def reference_only(*names: str) -> Iterator[None]:
    """Run the numpy references of the kernels ``names`` (default: all) inside the block, then
    restore the previous choice. Naming one kernel isolates it: an estimator run compares that
    kernel alone against its reference, the others compiled in both runs."""
    unknown = sorted(set(names) - set(KERNEL_NAMES))
    if unknown:
        raise ValueError(f"unknown kernels {unknown}; expected some of {list(KERNEL_NAMES)}")
    saved = dict(_ACTIVE)               # a lazy kernel not loaded yet stays unloaded after
    for name in names or KERNEL_NAMES:
        _ACTIVE[name] = None
    try:
        yield
    finally:
        for name in set(_ACTIVE) - set(saved):
            del _ACTIVE[name]
        _ACTIVE.update(saved)
