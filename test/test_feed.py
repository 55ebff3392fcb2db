"""The message -> engine glue: adapter reasons map to drop reasons through one table."""

from __future__ import annotations

import pytest

pytest.importorskip('rclpy')

from msg_adapters import AdapterError, AdapterReason  # noqa: E402
from startracker_align.core.reasons import DropReason, InfoCount  # noqa: E402
from startracker_align.feed import rejection_reason  # noqa: E402


@pytest.mark.parametrize('kind', ['attitude', 'stars'])
@pytest.mark.parametrize('reason', list(AdapterReason))
def test_every_adapter_reason_maps_to_a_drop_reason(reason, kind):
    got = rejection_reason(AdapterError('field', 'problem', reason), kind)
    assert isinstance(got, DropReason)
    if reason is AdapterReason.MALFORMED:
        assert got == (DropReason.BAD_ATTITUDE if kind == 'attitude'
                       else DropReason.BAD_CLOUD_LAYOUT)
    elif reason is AdapterReason.TOO_MANY_POINTS:  # only a cloud has points
        assert got == (DropReason.BAD_ATTITUDE if kind == 'attitude'
                       else DropReason.TOO_MANY_STARS)
    else:
        assert got.value == reason.value


def test_reason_comes_from_the_error_not_its_text():
    """The old string search counted any problem text containing "finite" as non-finite; the
    reason is now the one set where the error was raised."""
    error = AdapterError('data', 'expected a finite, nice layout', AdapterReason.MALFORMED)
    assert rejection_reason(error, 'stars') == DropReason.BAD_CLOUD_LAYOUT
    error = AdapterError('header.stamp.sec', 'expected an integer', AdapterReason.BAD_STAMP)
    assert rejection_reason(error, 'attitude') == DropReason.BAD_STAMP


def test_drop_reasons_and_information_counts_are_disjoint_and_string_valued():
    drops = {r.value for r in DropReason}
    info = {c.value for c in InfoCount}
    assert not drops & info
    assert DropReason.BAD_STAMP == 'bad_stamp' and InfoCount.PAIRS_REJECTED == 'pairs_rejected'
