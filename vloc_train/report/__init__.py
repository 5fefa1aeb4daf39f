"""The experiment report: every paper table the runs allow, on one Markdown + HTML page (``vloc-report``).

The paper tables' rows, paper figures and Markdown live here (``table1_siamese``,
``table2_segmentation``, ``table4_baselines``, ``table6_ablation``); the scripts under
``scripts/`` are thin command-line wrappers around them.
"""
