# The standard fault run: every robot of the three-robot fleet suffers every fault once,
# while it circles (times in seconds after the centre was clicked; they are staggered so
# that one robot at a time is hit, and a robot that was killed or frozen has time to come
# back before its next fault).
#   robotd sim --faults configs/faults/standard.yaml --out runs/faults
# Kinds: kill (SIGKILL), stop (SIGSTOP for `duration` s, then SIGCONT), lidar_unplug and
# base_unplug (the USB adapter pulled out for `duration` s), peers_cut (every peer link of
# the robot dead for `duration` s), noise (a `rate` share of the writes damaged on the
# `port`'s cable, both ways, for `duration` s).
faults:
  - {robot: lyon, at: 30, kind: kill}
  - {robot: nevers, at: 34, kind: lidar_unplug, duration: 5}
  - {robot: auckland, at: 38, kind: peers_cut, duration: 10}
  - {robot: nevers, at: 46, kind: base_unplug, duration: 3}
  - {robot: auckland, at: 52, kind: noise, port: base, duration: 5}
  - {robot: nevers, at: 58, kind: stop, duration: 6}
  - {robot: lyon, at: 62, kind: lidar_unplug, duration: 5}
  - {robot: auckland, at: 66, kind: kill}
  - {robot: lyon, at: 74, kind: base_unplug, duration: 3}
  - {robot: nevers, at: 84, kind: peers_cut, duration: 10}
  - {robot: lyon, at: 86, kind: noise, port: lidar, duration: 5}
  - {robot: auckland, at: 96, kind: lidar_unplug, duration: 5}
  - {robot: nevers, at: 100, kind: noise, port: base, duration: 5}
  - {robot: lyon, at: 100, kind: peers_cut, duration: 10}
  - {robot: auckland, at: 108, kind: base_unplug, duration: 3}
  - {robot: nevers, at: 112, kind: kill}
  - {robot: lyon, at: 116, kind: stop, duration: 6}
  - {robot: auckland, at: 120, kind: stop, duration: 6}
