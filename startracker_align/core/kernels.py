"""The compiled kernels of the core and the switch to their numpy references.

Some hot leaves of the per-exposure pipeline have a C implementation (``core/csrc/_<name>.c``,
built by ``setup.py`` into the extension module ``startracker_align.core._<name>``; see
``docs/architecture.md``, "Compiled kernels"). The numpy implementation next to each call site
stays the reference: it is what the kernel is tested against (property tests on random
inputs), what runs when the extension is not built, and what a reader checks the equations in.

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

KERNEL_NAMES: tuple[str, ...] = ("pairs_c", "polytope_c", "mvee_c", "attitude_c")
"""The compiled kernels the core knows (module ``startracker_align.core._<name>``)."""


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
        return importlib.import_module(f"{__package__}._{name}"), "built"
    except ImportError as exc:          # not built (a source checkout without build_ext)
        return None, f"not built ({exc})"


_LOADED: dict[str, tuple[ModuleType | None, str]] = {name: _load(name) for name in KERNEL_NAMES}
_REQUESTED: KernelBackend = _requested_backend()
_ACTIVE: dict[str, ModuleType | None] = {}


def _activate(backend: KernelBackend) -> None:
    for name in KERNEL_NAMES:
        module = _LOADED[name][0]
        _ACTIVE[name] = module if backend is KernelBackend.COMPILED else None


_activate(_REQUESTED)


def get(name: str) -> ModuleType | None:
    """The compiled module of kernel ``name`` when it is built and enabled, else ``None``."""
    return _ACTIVE[name]


def status() -> dict[str, str]:
    """``{kernel: 'compiled' | 'reference (why)'}`` of the running process."""
    out: dict[str, str] = {}
    for name in KERNEL_NAMES:
        module, why = _LOADED[name]
        if _ACTIVE[name] is not None:
            out[name] = KernelBackend.COMPILED.value
        elif module is None:
            out[name] = f"{KernelBackend.REFERENCE.value} ({why})"
        else:
            out[name] = f"{KernelBackend.REFERENCE.value} (selected)"
    return out


def all_compiled() -> bool:
    """Whether every kernel runs compiled."""
    return all(_ACTIVE[name] is not None for name in KERNEL_NAMES)


@contextlib.contextmanager
def reference_only(*names: str) -> Iterator[None]:
    """Run the numpy references of the kernels ``names`` (default: all) inside the block, then
    restore the previous choice. Naming one kernel isolates it: an estimator run compares that
    kernel alone against its reference, the others compiled in both runs."""
    unknown = sorted(set(names) - set(KERNEL_NAMES))
    if unknown:
        raise ValueError(f"unknown kernels {unknown}; expected some of {list(KERNEL_NAMES)}")
    saved = dict(_ACTIVE)
    for name in names or KERNEL_NAMES:
        _ACTIVE[name] = None
    try:
        yield
    finally:
        _ACTIVE.update(saved)
