"""The paper's Monte Carlo experiment, offline: truth once, noisy runs, statistics, report and figures.

- :mod:`.truth`   the 9-bus simulation sampled as generator 2's PMU at 60 frames/s (noise-free)
- :mod:`.setup`   the documented rule that sets each filter's x0, P0, Q and R
- :mod:`.run`     one Monte Carlo run: noise on P and Q, every filter on the same noisy data
- :mod:`.stats`   confidence intervals, paired tests, consistency bounds
- :mod:`.report`  results.json and report.md
- :mod:`.figures` the paper's figures 5-8 and the sensitivity plots (matplotlib, PNG)
- :mod:`.main`    the whole experiment, as called by ``pmu-emulator reproduce``
"""
