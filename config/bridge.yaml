# Bridge node (touch_bridge.bridge_node, `ros2 run touch_bridge bridge_node`): every parameter
# with its default. Load with `--ros-args --params-file config/bridge.yaml`.
# Descriptions and ranges: `ros2 param describe /palpate_bridge <name>` or docs/bridge.md.
palpate_bridge:
  ros__parameters:
    page: true                   # serve the multi-touch browser page
    host: 127.0.0.1              # page server bind address; anything but loopback needs a token
    port: 8765                   # page server port, 0 = any free port (the URL is logged)
    token: ""                    # shared secret for ?token= (>= 8 characters); empty = none (loopback only)
    allowed_origins: [""]        # extra WebSocket Origins accepted; [""] = only the page's own origin
    max_frame_bytes: 65536       # largest WebSocket frame from a page [bytes]; bigger closes the client
    max_clients: 8               # simultaneous page connections
    script_path: ""              # scripted strokes (YAML/JSON) played after the first poses; "" = none
    max_script_bytes: 4194304    # size cap of script_path [bytes]; a bigger file is refused at start
    script_delay_s: 0.5          # wait after the first poses before the script starts [s]
    rviz_feedback_topic: /palpate_rviz/feedback   # RViz marker feedback passed to /touch; "" = off
    rerun: none                  # none | spawn (native viewer) | serve (web viewer, 127.0.0.1) | save (.rrd)
    rerun_input: true            # with rerun: serve, also serve the viewer page whose clicks grab the heart
    rerun_save_path: palpate.rrd # file for rerun: save
    rerun_every: 1               # log every n-th pose frame to Rerun
    rerun_graph: true            # draw the particle graph (line strips) in Rerun
    rerun_graph_every: 4         # ... every n-th Rerun frame (7.6 k edges cost ~4 ms a frame)
    rerun_grpc_port: 0           # viewer gRPC port (0 = Rerun's default for spawn, a free one for serve)
    rerun_web_port: 0            # web viewer HTTP port for serve (0 = a free one)
    skin_threads: 1              # threads for skinning in the bridge: 1 serial, N parallel (same result), 0 auto
    raycast_backend: auto        # auto | embree | numba: ray casting on the deformed surface
    frame_id: palpate_model      # frame stamped on /touch and /cut
    diagnostics_period_s: 1.0    # /diagnostics period [s]
    image_path: ""               # CT/MR on the labels' grid, shown as slices on the page (palpate up --image);
                                 # refused with the reason when its grid differs from the model's; "" = none
    image_max_side: 256          # the page's copy of the image: at most this many voxels a side (uint8)
    keep_alive_s: 0.5            # KEEP_ALIVE on /touch for each held touch every this many s; the sim ends
                                 # touches not heard of for its touch_timeout_s (0 = send none)
    # A haptic arm or 6-DoF mouse (docs/bridge.md, "Devices"): with device.pose_topic or
    # device.button_topic set, the bridge starts the haptic node (touch_bridge.haptic_node) for it.
    device.kind: haptic          # haptic (pose topic drives the tool) | spacemouse (Joy axes move it)
    device.pose_topic: ""        # geometry_msgs/PoseStamped of the tool ("" = no haptic device)
    device.button_topic: ""      # sensor_msgs/Joy: buttons[0] held = grab, buttons[1] pressed = pin / unpin
    device.force_topic: ""       # geometry_msgs/WrenchStamped out, at device.rate_hz ("" = no force output)
    device.touch_id: haptic0     # touch id of the device's touches (after a pin: haptic0.2, haptic0.3, ...)
    device.frame_id: ""          # frame the device's poses are stamped in; "" accepts any
    device.rate_hz: 1000.0       # force output rate [Hz]
    device.scale: 1.0            # device metres -> model metres
    device.offset: [0.0, 0.0, 0.0]  # model point of the device origin [m]
    device.max_force: 3.0        # force clamp [N] (a desk device's continuous limit)
    device.max_force_step: 0.1   # steepest change of the force output [N/ms]: 3 N -> 0 in 30 ms
    device.max_stiffness: 400.0  # cap of the local model's stiffness between sim frames [N/m]
    device.sim_timeout_s: 0.1    # no sim force for this long: the force goes to zero [s]
    device.force_on_start: false # render force from the start (else call ~/enable_force on the haptic node)
    device.contact: true         # the free tool is a probe (/probes): it presses the surface, slides, lets go
    device.tool_radius: 0.003    # radius of the tool's probe [m]: at least the surface's edge length
    device.speed: 0.05           # spacemouse: tool speed at full deflection [m/s]
