"""Post-flight analysis of a run folder: series (``series``), metrics (``metrics``), figures
(``plots``), the report (``report``), PX4 ULog alignment (``ulog``) and ``giveway analyze``
(``cli``).
"""
