"""The planning kernels release the GIL. The daemon plans on a worker thread while its
pattern ticks, the simulated world's physics and the event loop run in the same process;
a numba kernel that kept the GIL stopped all of them for as long as a search ran (on a busy
machine the simulated world fell 2-4 s behind during a re-plan and its robots lurched out
of their traps when it lost that time)."""

from __future__ import annotations

import pkgutil
from importlib import import_module

import oetdm.pipeline.planning as planning


def _kernels():
    for info in pkgutil.iter_modules(planning.__path__):
        mod = import_module(f"{planning.__name__}.{info.name}")
        for name, obj in vars(mod).items():
            if hasattr(obj, "targetoptions") and getattr(obj, "__module__", "") == mod.__name__:
                yield f"{mod.__name__}.{name}", obj


def test_every_planning_kernel_releases_the_gil():
    kernels = dict(_kernels())
    assert len(kernels) >= 10, sorted(kernels)  # the search, the clearance tests, the heap...
    # the search's clock (object mode: it takes the GIL for a moment every 64 expansions)
    clock = {"oetdm.pipeline.planning.sipp._now"}
    holding = sorted(name for name, k in kernels.items() if not k.targetoptions.get("nogil") and name not in clock)
    assert not holding, holding
