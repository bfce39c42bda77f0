"""The replication study's analysis, a room for each kind of thing (benchmarks/plot.py is its one command):
rules (what each verdict means, as summary.md quotes it), runs (the committed runs as tables of scores), stats
(the statistics, pure functions on arrays), report and arms (summary.md's sections), figures."""
