"""The parallel generate run's progress bar counts only the tree records this run writes."""

from __future__ import annotations

import os

from headless.generate import count_new_records, record_times


def test_a_resumed_run_counts_only_records_written_since_it_started(tmp_path):
    trees = tmp_path / "trees"
    for name in ("tree_000", "tree_001", "tree_002"):
        (trees / name).mkdir(parents=True)
    old = [trees / "tree_000" / "samples.json", trees / "tree_001" / "samples.json"]
    for path in old:
        path.write_text("{}")
        os.utime(path, ns=(1_000_000_000, 1_000_000_000))  # written long ago, by the run being resumed
    before = record_times(trees, "samples.json")
    assert count_new_records(trees, "samples.json", before) == 0

    (trees / "tree_002" / "samples.json").write_text("{}")  # a new tree
    assert count_new_records(trees, "samples.json", before) == 1
    old[0].write_text('{"rebuilt": true}')  # a stale tree rebuilt under new settings
    os.utime(old[0], ns=(2_000_000_000, 2_000_000_000))
    assert count_new_records(trees, "samples.json", before) == 2
    (trees / "tree_000" / "tree.json").write_text("{}")  # another record kind is not counted
    assert count_new_records(trees, "samples.json", before) == 2
