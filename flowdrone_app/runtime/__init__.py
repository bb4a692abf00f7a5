"""Runtime: the clock, the supervisor and its coroutines, the flight log."""
