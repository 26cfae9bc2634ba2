"""The demo's table is read row by row; a row without latencies is skipped."""

import graph_latency

ROW = "{:<9} {:<9} {:<18} [1.00 0.00 1.00 1.00 1.00] [1.00 0.00 1.00 1.00 1.00] {} {} {}"
TABLE = "\n".join([
    "word heard as decision published trajectory fingers reached end->traj ms node ms",
    ROW.format("one", "one", "command", 472, 216, 1070),
    ROW.format("on", "on", "uncertain_relaxed", 400, 150, 2),
    ROW.format("zero", "zero", "command", "n/a", "n/a", "n/a"),
    "",
    "27/27 words left the hand in their vocabulary gesture (every finger within 0.25).",
])


def test_rows_and_their_percentiles_come_from_the_table():
    rows = graph_latency.parse_table(TABLE)
    assert [(r["word"], r["decision"]) for r in rows] == [("one", "command"),
                                                          ("on", "uncertain_relaxed")]
    summary = graph_latency.summarise(rows)
    assert summary["utterances"] == 2
    assert summary["speech_end_to_trajectory_ms"]["p50"] == 436.0
    assert summary["node_ms"]["p95"] > 209.0
