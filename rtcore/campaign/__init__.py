"""Fault campaigns: many seeded runs of the controller as Dask tasks, their table and statistics.

``spec`` reads the campaign file and lists its runs; ``engine`` runs them on a Dask cluster;
``table`` keeps one Parquet row per run; ``summary`` and ``plots`` make the figures. What a
run *is* (its config, scenario, commissioning and report) is ``rtcore.cli.campaign_runs``:
the engine is handed those functions and sends them to the workers.
"""
