"""The operator's station: ``robotd station``, run on the operator's computer.

It joins the fleet over the operator link (:mod:`robotd.net.operator_plugin` is the robot's end,
:mod:`robotd.net.wire` the protocol) with its own key, serves one Foxglove WebSocket server
with every robot's map, scan, pose and frames under its name and the fleet's merged map
(:mod:`robotd.station.server`), and turns the Foxglove/Lichtblick panels' publishes into
commands (:mod:`robotd.station.panels`). The same commands run from a terminal
(:mod:`robotd.station.cli`: status, center, goal, stop, save-maps, layout), without
importing numba.
"""
