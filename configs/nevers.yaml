# Robot "nevers" of the report's three-robot fleet (Lyon, Nevers, Auckland; Fig. 3.8).
# Check with: robotd config check configs/nevers.yaml
name: nevers
state_dir: /var/lib/robotd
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
  listen_port: 47102
  key_file: /etc/robotd/fleet.key
  peers:
    - {name: lyon, host: 192.168.1.11, port: 47101}
    - {name: auckland, host: 192.168.1.13, port: 47103}
merge:
  method: similarity
  roi_size: 5.7
log:
  level: info
