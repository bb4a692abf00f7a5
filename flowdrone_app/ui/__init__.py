"""The operator's views of a flight: the terminal dashboard and the live web telemetry (read-only).

Both read :class:`flowdrone_app.runtime.telemetry_hub.TelemetryHub` and nothing else; neither can change
the flight. ``dashboard`` needs rich, ``server`` needs aiohttp; import the one you use.
"""
