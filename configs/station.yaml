# The operator's station for the shipped fleet (robotd station --config configs/station.yaml).
# Its key is the one each robot lists under net.operators (/etc/robotd/operators/operator.key);
# copy it next to this file, owner-only (docs/deployment.md, "The operator's station").
name: operator
key_file: operator.key            # relative to this file's folder
robots:
  - {name: lyon, host: 192.168.1.11, port: 47200}       # each robot's net.operator.listen_port
  - {name: nevers, host: 192.168.1.12, port: 47200}
  - {name: auckland, host: 192.168.1.13, port: 47200}
foxglove: {host: 127.0.0.1, port: 8765}                  # loopback: whoever reaches it can steer
