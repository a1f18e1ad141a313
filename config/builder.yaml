# Builder node (dual_model_builder.builder_node, `ros2 run dual_model_builder builder_node`):
# every parameter with its default. Load with `--ros-args --params-file config/builder.yaml`.
# Build parameters are read once at start (read-only); see docs/ros.md.
palpate_builder:
  ros__parameters:
    input_path: ""          # segmented volume (NIfTI, NRRD, MHA/MHD, DICOM folder, .npy/.npz); "" = the embedded phantom
    # labels: [205]         # label values forming the foreground; unset = binary mask (every non-zero voxel)
    particles: 2100         # target number of graph particles (paper: 2100)
    edge_factor: 1.9        # mesh reduction stops when every edge exceeds this x the initial mean edge length
    reducer: shortest       # shortest (the paper's rule) | quadric
    graph_method: matching  # matching (fast rounds) | greedy (the exact shortest-edge-first rule)
    seed: 0                 # random tie-breaking (and the phantom's jitter)
    phantom_scale: 1.0      # phantom grid relative to 256 x 256 x 70, 0.2..4 (2.0 = paper scale)
    output_path: ""         # also save the model here; a file saved with the same inputs is republished, not rebuilt
    # state_dir: folder of the cut history, the cut model and the undo stack (one set per node and
    #   base model), default $XDG_STATE_HOME/palpate or ~/.local/state/palpate; "" = beside output_path, or none
    cut_radius_mm: 2.0      # brush radius of a cut [mm]
    diagnostics_period_s: 0.5
    image_path: ""          # the CT/MR the labels were drawn on (palpate up --image); checked against the labels'
                            # grid after each build, refused with the reason otherwise; "" = none
