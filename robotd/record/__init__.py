"""Recording, replay and live view: MCAP files and a WebSocket server for Foxglove/Lichtblick.

Channels of a recording (and of the live server):

=====================  ===========================  ==========================================
topic                  schema                       from
=====================  ===========================  ==========================================
``/scan``              foxglove.LaserScan           ``scan`` (invalid samples as NaN)
``/odom``              foxglove.Odometry            ``odom`` (frame ``odom``)
``/pose``              foxglove.PoseInFrame         ``pose`` (base_link in map)
``/tf``                foxglove.FrameTransforms     ``frames`` edges; ``pose`` until the
                                                    frame tree places base_link itself
``/map``               foxglove.Grid                ``map``: ``shade`` uint8 (map_server
                                                    grey), ``occupancy`` int8 (ROS values)
``/peers/<p>/pose``    foxglove.PoseInFrame         ``peer_state`` (frame ``center/<p>``)
``/peers/<p>/map``     foxglove.Grid                ``peer_state`` (frame ``center/<p>``)
``/peers``             JSON robotd.PeerSummary      ``peer_state`` without map cells
``/log``               foxglove.Log                 structlog events (:mod:`.logs`)
``/robotd/<topic>``    JSON robotd.<Message>        every recorded topic, exact
                                                    (:mod:`.codec`); what replay reads
=====================  ===========================  ==========================================

The live server sends ``/robotd/<topic>`` only for topics without a Foxglove schema
(merge, nav_status, center, safety...). Each file carries the robot's config as the
attachment ``robotd.yaml`` and a ``robotd`` metadata record.
"""
