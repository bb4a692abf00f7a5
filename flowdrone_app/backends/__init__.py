"""Backends: vehicles (sim, MAVSDK) and, later, DAQs, behind small Protocols."""
