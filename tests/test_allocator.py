"""The command line's malloc settings (torchspline/_allocator.py): freed memory is kept for reuse."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchspline import _allocator

_FAULTS = """
import resource, sys, torch
from torchspline import _allocator
if sys.argv[1] == "1":
    assert _allocator.keep_freed_memory()
sizes = [(1 + (7 * i) % 19) * 131072 for i in range(60)]  # 1 to 19 MB of float64, as temporaries vary
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for n in sizes:
    x = torch.empty(n, dtype=torch.float64).fill_(1.0)
    del x
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _page_faults(keep: bool) -> int:
    done = subprocess.run([sys.executable, "-c", _FAULTS, "1" if keep else "0"], capture_output=True, text=True, timeout=120, check=True)
    return int(done.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_kept_memory_spares_the_page_faults_of_new_temporaries():
    # Measured 20,199 page faults with glibc's defaults, 9,186 with the settings (the heap's first growth).
    default, kept = _page_faults(False), _page_faults(True)
    assert kept < 0.7 * default, (kept, default)


def test_keep_freed_memory_reports_what_it_did(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert _allocator.keep_freed_memory() is False
