"""PX4 SITL as a target FlowDrone can fly: a PX4 build the user made, started, watched and stopped.

FlowDrone contains no PX4 code, no PX4 binary and nothing that builds PX4. The user builds PX4
v1.15's ``px4_sitl_default`` as PX4's own documentation says; this package finds that build
(:mod:`sim.px4_sitl.locate`), runs it headless with its built-in SIH quad-X physics in a fresh working
folder (:mod:`sim.px4_sitl.process`), and puts it behind the MAVSDK vehicle backend
(:mod:`sim.px4_sitl.vehicle`, ``flowdrone fly --backend px4-sitl``). docs/PX4_SITL.md says how.
"""
