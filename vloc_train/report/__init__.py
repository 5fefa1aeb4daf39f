"""The experiment report: every paper table the runs allow, on one Markdown + HTML page (``vloc-report``).

- ``table1_siamese``, ``table2_segmentation``, ``table4_baselines``, ``table6_ablation``: each
  paper table's rows, paper figures and Markdown (``scripts/table*.py`` are thin wrappers).
- ``collect``: the training runs, system-table outputs and bench files under the given paths,
  with each run's provenance as its files record it.
- ``curves``: training curves from the CSV / TensorBoard logs, PR curves from saved pair scores.
- ``page``: the page as Markdown (figures beside it) and self-contained HTML, written atomically.
- ``build``: the sections, in order, from what ``collect`` found.

The command itself is ``vloc_train.cli.report`` (docs/report.md).
"""
