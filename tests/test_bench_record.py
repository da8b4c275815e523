"""The live recording bench's count of published messages from their sequence numbers."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from omnitilt.bench.record import published_count


@st.composite
def numbered_with_drops(draw: st.DrawFn) -> tuple[list[int], int]:
    """(received sequence numbers, messages published): ``n`` messages numbered from a random start
    in steps of ``k``, with at most a third of the inner ones lost, never two in a row."""
    n = draw(st.integers(1, 300))
    k = draw(st.integers(1, 20))
    start = draw(st.integers(0, 10**6))
    numbers = [start + i * k for i in range(n)]
    lost: set[int] = set()
    for i in draw(st.lists(st.integers(1, max(1, n - 2)), max_size=max(0, (n - 2) // 3))):
        if 0 < i < n - 1 and not lost & {i - 1, i + 1}:
            lost.add(i)
    return [x for i, x in enumerate(numbers) if i not in lost], n


@given(numbered_with_drops())
def test_the_published_count_fills_the_gaps_of_a_stream_at_its_own_step(case) -> None:
    received, published = case
    assert published_count(received) == published, (received[:10], published)


def test_a_restarted_publisher_starts_a_new_span() -> None:
    assert published_count([5, 6, 7, 1, 2]) == 5  # 5..7, then 1..2 after a restart
    assert published_count([10, 20, 40, 0, 10]) == 6  # one of the 100 Hz copies lost before the restart
    assert published_count([3]) == 1
