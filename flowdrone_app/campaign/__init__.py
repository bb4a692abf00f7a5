"""Experiment campaigns: many seeded flights from one file, flown in parallel, and their report.

``spec`` reads and expands a campaign file (:func:`spec.load_campaign`), ``runner`` flies it resumably
(:func:`runner.run_campaign`) through an executor of ``executors`` (local processes, or Ray) and
``worker`` flies one flight of it, ``evaluate`` is the Table I evaluation through the application.
``report`` rebuilds the paper's Table I and figures from the flight logs alone (:func:`report.build_report`)
from ``results`` (the logs read back), ``statistics``, ``summary``, ``tables``, ``plots``, ``html_page``
and ``reliability`` (fault campaigns); ``logs`` knows the campaign folder's layout, ``cli`` adds the
``campaign`` and ``report`` commands.
Nothing is imported here, so that ``flowdrone`` pays for none of it until a campaign command runs.
"""
