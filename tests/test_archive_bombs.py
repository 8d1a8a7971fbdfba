"""Hostile SB3 archives (built small here by :mod:`riskmpc.agents.rl.archive_bombs`) are refused
with a ValueError that says why, before they can take memory: the default suite at 64 MiB,
the slow one at the issue's 1 GiB with each refusal's peak RSS measured in a fresh process.
"""

from __future__ import annotations

import pytest

from riskmpc.agents.rl import archive_bombs
from riskmpc.agents.rl.policy_archive import MAX_WEIGHTS_BYTES, read_policy_arrays

pytestmark = pytest.mark.in_process  # runs riskmpc in this process only (conftest.py)

WHY = {"inflate": "policy.pth declares 67108864 bytes, more than the 33554432",
       "storage": "storage '0' declares 16777216 elements, more than its entry holds",
       "stride": "a zero stride on a dimension longer than 1",
       "count": "storage '0' declares 16777216 elements, more than its entry holds",
       "encrypted": "an entry is encrypted (password-protected archives are not supported)",
       "truncated": "the file is truncated or damaged"}


@pytest.mark.parametrize("kind", sorted(archive_bombs.KINDS))
def test_hostile_archives_are_refused(tmp_path, kind):
    assert MAX_WEIGHTS_BYTES < 2**26  # the archives below exceed the cap
    path = archive_bombs.build(kind, tmp_path, size=2**26)
    assert path.stat().st_size < 2**20
    with pytest.raises(ValueError, match=f"^.*{path.name}.*") as refused:
        read_policy_arrays(path)
    assert WHY[kind] in str(refused.value)


@pytest.mark.slow
def test_each_refusal_peaks_under_200_mb(tmp_path):
    assert archive_bombs.PEAK_LIMIT_MB == 200
    readings = archive_bombs.read_archives(tmp_path, size=2**30)
    assert [r.kind for r in readings] == ["shipped", *archive_bombs.KINDS]  # the shipped loads
    assert [r for r in readings if r.failed] == []
