"""Side-by-side benchmarks of the course, not part of ``make test``.

- ``python -m benchmarks`` (``make bench``): rlcourse's agents against Stable-Baselines3, same
  machine, same run, interleaved, each run in a fresh one-thread subprocess; plus the raw step
  rate of the environments (:mod:`benchmarks.agents`).
- ``python -m benchmarks.course`` (``make bench-course``): the book's cold build and warm
  rebuild, each chapter's cold execution time (in the build and alone), and autograding each
  assignment (:mod:`benchmarks.course`).

Both write their results as JSON to ``benchmarks/results/`` and regenerate the book's appendix
``book/appendix_speed.md`` from the latest results (:mod:`benchmarks.report`).
"""
