"""benchmarks/run.py: a partial run replaces its own sections and keeps all the others."""

from benchmarks.run import BENCHMARKS, merge_sections


def test_partial_run_keeps_other_and_hand_run_sections():
    (_, first), (_, second) = BENCHMARKS[0], BENCHMARKS[1]
    old = (
        f"# Benchmarks\n\nold head\n\n## {first}\n\nold first\n\n## {second}\n\nold second\n"
        "\n## Batches (hand-run)\n\nmy table\n"
    )
    new = f"# Benchmarks\n\nnew head\n\n## {second}\n\nnew second\n"
    out = merge_sections(old, new)
    assert "new head" in out and "old head" not in out
    assert "old first" in out and "new second" in out and "old second" not in out
    assert "my table" in out
    assert out.index(first) < out.index(second) < out.index("Batches (hand-run)")
