# Sim node (dual_model_sim.sim_node, `ros2 run dual_model_sim sim_node`): every parameter
# with its default. Load with `--ros-args --params-file config/sim.yaml`.
# Descriptions and ranges: `ros2 param describe /palpate_sim <name>` or docs/ros.md.
palpate_sim:
  ros__parameters:
    rate_hz: 60.0                # solver step and /particle_poses publish rate [Hz], 1..1000, changeable at run time
    step_clock: timer            # timer: rclpy timer (skips missed periods) | thread: absolute deadlines, catches up after a late wake
    max_catch_up: 3              # thread clock: frames stepped back to back after a late wake
    frame_id: palpate_model      # frame of the rest particles, stamped on poses; touches in another frame are refused
    queue_size: 256              # most touch events waiting for the next step (moves of one touch coalesce)
    diagnostics_period_s: 1.0    # /diagnostics period [s]
    threads: 0                   # the step's threads: 0 = auto (one under 8 000 particles, else the faster of one and all cores, timed), N = at most N
    pin_reattach_factor: 1.5     # on a new model, keep a pin if a particle lies within this many median edge lengths
    touch_timeout_s: 3.0         # end an unpinned touch not heard of (KEEP_ALIVE counts) this long [s]; 0 = never
    keyframe_period_s: 1.0       # seconds between keyframes on /palpate_sim/keyframe (the whole state: replay starts there); one after each new model too; 0 = none
    keep_pins_on_exit: false     # keep the pins file on a clean exit too (false: only a crash keeps the pins)
    force_touch_ids: [haptic0]   # touch ids whose ~/touch_force/<id> topics exist from the start (devices)
    # state_dir: folder of the pins file, default $XDG_STATE_HOME/palpate or ~/.local/state/palpate;
    # "" = pins are not persisted (left out here so that the default follows the environment)
    # Solver (dual_model_sim.params.SolverParams), all changeable at run time, validated:
    solver.time_step: 0.016666666666666666   # simulated seconds per step (one frame), (0, 0.1]
    solver.substeps: 1                       # sub-steps per step, 1..64
    solver.iterations: 4                     # shape-matching iterations per sub-step, 1..200
    solver.rotation_iterations: 1            # rotation-extraction iterations, 1..20
    solver.youngs_modulus: 18000.0           # [Pa] material stiffness (passive myocardium), (0, 1e9]
    solver.poisson_ratio: 0.45                # [1] Poisson's ratio, [0, 0.49]: a volumetric term resists volume change (tissue ~0.45-0.49)
    solver.use_compliances: false            # expert: stiffness from the two compliances below, not youngs_modulus
    solver.shape_compliance: 0.0002          # [s^2] use_compliances only: 0 = rigid groups, larger = softer, 0..10
    solver.damping: 3.0                      # [1/s] velocity damping rate, 0..1000
    solver.touch_compliance: 0.00001         # [s^2] use_compliances only: touch links, 0 = hard, 0..10
    solver.touch_particles: 4                # particles a touch is tied to when touch_radius is 0, 1..64
    solver.touch_radius: 0.0                 # [m] > 0: a touch grabs the material within this radius, 0..1
    solver.anchor: auto                      # auto = held by the vessels' cut ends, else the open base
                                             # (pins anchor0, ...); tether = every particle tied softly;
                                             # none = floats (the paper's model)
    solver.pericardium_stiffness: 300000.0   # [Pa/m] anchor auto: the pericardium's springs along the
                                             # surface normal (the heart slides along them); 0 = none
    solver.tether: false                     # tie every particle to its rest position
    solver.tether_compliance: 0.01           # [s^2] tether compliance, (0, 1e6]
    solver.gravity: [0.0, 0.0, 0.0]          # [m/s^2] in the model frame
    solver.max_speed: 5.0                    # [m/s] particle speed limit
    solver.max_angular_speed: 200.0          # [rad/s] angular speed limit
    solver.divergence_factor: 20.0           # a step leaving this many model radii is undone
    # A material per structure [Pa]: materials.<key>.youngs_modulus, where <key> is a label
    # value of the model as label_<value> (label_205) or a structure name as a token (aorta,
    # left_atrium);
    # structures not listed get solver.youngs_modulus.  Refused (the old value kept): a value
    # <= 0 or not finite, a key the model has no structure for, any table for a model
    # without labels.  For example, the phantom built with a stiff inclusion (label 7):
    # materials:
    #   label_7: {youngs_modulus: 180000.0}     # 10x myocardium: the palpable lump
    #   aorta: {youngs_modulus: 40000.0}
