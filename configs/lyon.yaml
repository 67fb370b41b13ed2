# Robot "lyon" of the report's three-robot fleet (Lyon, Nevers, Auckland; Fig. 3.8).
# Check with: robotd config check configs/lyon.yaml
name: lyon
state_dir: /var/lib/robotd
# robotd's default pipeline, and the recorder
pipeline: [kobuki, rplidar, slam, safety, center, nav, planner, ctl, peers, operator, merge, record]
devices:
  lidar:
    port: /dev/rplidar        # udev rule deploy/99-robotd.rules
    baud: 115200
    model: A1
    mount_yaw_deg: 0.0        # yaw of the lidar's 0° mark in base_link: measure it on each robot
  base:
    port: /dev/kobuki
    deadman_s: 0.6
slam:
  particles: 30
  delta: 0.05
  maxUrange: 5.0              # the A1 is reliable to about 5 m (report §3.1: "around 4 m")
  maxRange: 12.0
  map_update_interval: 2.0
nav:
  controller:
    speed: 0.15
  circle_steps: 8             # one full circle in eight 45° steps once the centre is set
net:
  listen_port: 47101
  key_file: /etc/robotd/fleet.key
  operators:                  # stations this robot takes commands from (robotd station)
    - {name: operator, key_file: /etc/robotd/operators/operator.key}
  peers:
    - {name: nevers, host: 192.168.1.12, port: 47102}
    - {name: auckland, host: 192.168.1.13, port: 47103}
merge:
  method: similarity
  roi_size: 5.7
record:
  directory: recordings       # under state_dir
  max_file_mb: 256            # rotated at this size
  max_total_mb: 16384         # oldest files removed first: about 3 days at about 200 MiB/h
  flush_s: 0.5                # a SIGKILL loses about this much of the newest data
log:
  level: info
