"""CompletionReading: its checks, the scan-first angle weight it gives per number of mirrored completions, and the
scans too sparse for a completion's diameter."""

from __future__ import annotations

import pytest

from onnx_export.runtime import MIRRORS, CompletionReading
from real2sim.traits import SCAN_FIRST_ANGLE_WEIGHT


def test_the_angle_is_meaned_only_over_the_median_of_all_the_mirrors():
    reading = CompletionReading()
    assert reading.scan_first_angle_weight == SCAN_FIRST_ANGLE_WEIGHT
    assert reading.scan_first_angle_weight_for(len(MIRRORS)) == SCAN_FIRST_ANGLE_WEIGHT
    for fewer in range(1, len(MIRRORS)):  # one completion's angle meaned with the scan's reads worse than the scan
        assert reading.scan_first_angle_weight_for(fewer) == 0.0
    assert CompletionReading(scan_first_angle_weight=0.0).scan_first_angle_weight_for(len(MIRRORS)) == 0.0


@pytest.mark.parametrize("fields, message", [
    ({"mirrors": 0}, "mirrors must be 1 to 4"),
    ({"scan_diameter_from_mm": -1.0}, "scan_diameter_from_mm must be 0"),
    ({"scan_first_angle_weight": 1.5}, "scan_first_angle_weight must be 0 to 1, got 1.5"),
    ({"scan_first_angle_weight": -0.1}, "scan_first_angle_weight must be 0 to 1"),
    ({"skeleton_diameter_window_m": (0.1, 0.01)}, "the first the nearer"),
    ({"max_scan_spacing_mm": -1.0}, "max_scan_spacing_mm must be 0 \\(never\\) or more, got -1.0"),
])
def test_bad_settings_are_refused_naming_the_field(fields, message):
    with pytest.raises(ValueError, match=message):
        CompletionReading(**fields)


def test_a_completion_of_a_scan_sparser_than_the_limit_gives_no_diameter():
    reading = CompletionReading(max_scan_spacing_mm=3.0)
    assert reading.sparse_scan_reason(1.4) is None and reading.sparse_scan_reason(3.0) is None
    assert reading.sparse_scan_reason(float("nan")) is None  # a scan of one point: nothing to say
    reason = reading.sparse_scan_reason(9.56)
    assert "9.6 mm apart" in reason and "3 mm" in reason
    assert CompletionReading(max_scan_spacing_mm=0.0).sparse_scan_reason(50.0) is None  # 0: never


def test_a_sparse_scans_completion_loses_its_diameter_and_nothing_else():
    from real2sim.traits import BranchTraits

    completion = BranchTraits(diameter_mm=12.0, crotch_angle_deg=55.0, method={"diameter_mm": "skeleton"},
                              filled_from={"diameter_mm": "skeleton"})
    reading = CompletionReading(max_scan_spacing_mm=3.0)
    assert reading.without_diameter_if_sparse(completion, 2.9) is completion
    withheld = reading.without_diameter_if_sparse(completion, 9.6)
    assert withheld.diameter_mm is None and withheld.crotch_angle_deg == 55.0
    assert withheld.reasons["diameter_mm"] == reading.sparse_scan_reason(9.6)
    assert completion.diameter_mm == 12.0
