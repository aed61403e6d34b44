# The paper's experiment (Section VI gains, Fig. 3 trajectory) on the default simulated stage.
# GENERATED from the node schemas by `python -m piezo_sim.config --write`; do not edit by hand:
# copy it and pass your copy with --params-file (or to piezo_sim.simulate --config).
# `/**/name` matches the node in any namespace (several axes, remapping).
/**/piezo_plant:
  ros__parameters:
    joint_name: piezo  # joint name in JointState/JointTrajectory messages; messages for another joint are ignored
    fs: 2500.0  # sample rate of the loop [Hz]
    qos_reliability: reliable  # reliability of the loop topics (position, voltage, setpoint); 'reliable' with depth 1 still gives the newest sample and lets default-QoS tools (echo, bag) connect
    qos_depth: 1  # history depth (KEEP_LAST) of the loop topics; 1 = newest sample only, no backlog
    diagnostics_period: 1.0  # period of /diagnostics [s]
    m: 0.105  # effective mass of eq. 2 (volt units) [V s^2/m]
    b: 3000.0  # effective damping of eq. 2 [V s/m]
    k: 2000000.0  # effective stiffness of eq. 2 (45 um at 100 V with the hysteresis share) [V/m]
    hysteresis: bouc_wen  # hysteresis model driven by the stack voltage
    bw_a: 0.3  # Bouc-Wen a (dimensionless), h_dot = a u_dot - beta |u_dot| h - gamma u_dot |h|
    bw_beta: 0.03  # Bouc-Wen beta [1/V]
    bw_gamma: 0.0  # Bouc-Wen gamma [1/V]
    v_dc: 2.0  # constant disturbance v_dc of eq. 2 [V]
    v_dn_amplitudes: [0.1, 0.05]  # amplitudes of the sinusoids of the time-varying disturbance v_dn [V]
    v_dn_frequencies_hz: [50.0, 120.0]  # frequencies of those sinusoids [Hz]
    v_dn_noise_std: 0.02  # standard deviation of the band-limited noise in v_dn [V]
    v_dn_noise_cutoff_hz: 100.0  # cut-off of that noise's first-order filter [Hz]
    f_e: 0.0  # constant external load f_e of eq. 2 [V]
    f_e_step: 0.0  # load step added at f_e_step_time [V]
    f_e_step_time: 0.3  # time of the load step [s]
    amp_v_min: -20.0  # amplifier lower output limit [V]
    amp_v_max: 120.0  # amplifier upper output limit [V]
    amp_bandwidth_hz: 5000.0  # amplifier first-order bandwidth [Hz]
    dac_bits: 16  # D/A resolution over the amplifier range [bit]
    sensor_min: 0.0  # sensor range, lower end [m]
    sensor_max: 4.5e-05  # sensor range, upper end [m]
    adc_bits: 16  # A/D resolution over the sensor range [bit]
    sensor_noise_std: 2.0e-09  # strain-gauge noise (Gaussian, seeded) [m]
    seed: 1  # seed of the disturbance and sensor noise
    x0: 0.0  # initial position, at rest [m]
    lockstep: false  # advance one sample only when the command answering the previous one has arrived, and publish /clock (use with use_sim_time)
    lockstep_wait_for: ''  # lockstep: before sample 0, also wait until this latched std_msgs/Bool topic reads true (a relative name resolves in the plant's namespace: recorder/ready is the ~/ready of a recorder beside it), so that an observer started with the loop has every sample from the first; empty: wait for the loop only
    lockstep_timeout: 2.0  # lockstep: report an ERROR on /diagnostics when no command arrived for this long (wall time), and keep waiting [s]
    command_delay_samples: 0.0  # lockstep and in process: the command computed from sample k takes effect this many sample periods after t_k (0: from t_k on; 1: from t_(k+1) on; fractions switch inside the interval, as a real-time command does when it arrives), to predict real-time accuracy; real time applies each command at its arrival instead [samples]
    steps: 0  # stop after this many samples (0 = run forever)
    exit_when_done: false  # steps > 0: end the process once the steps are done (ros2 launch then shuts the loop down); false: stay up, ~/done true
    command_timeout: 0.5  # real time: after command_timeout * fs samples published with no command since, the plant ramps its voltage to safe_voltage (a dead controller must not hold the stage at a stale voltage); counted in samples the plant published, so a stall of the plant itself does not count [s]
    safe_voltage: 0.0  # voltage the plant ramps to on a command timeout [V]
    safe_ramp_rate: 1000.0  # slew rate of that ramp [V/s]
    ground_truth_publish_rate: 50.0  # real time: rate of ~/ground_truth, every round(fs/rate)-th sample (the analysis then takes the error of the measured position, published at every sample); >= fs: every sample. Lockstep always publishes every sample [Hz]
    course_horizon: 0.0  # the sim driver: > 0 makes its D/A a buffered, hardware-timed output that follows the loop's course (write_course: the voltage and its rate) for up to this long after each write, so a stalled loop leaves the stage on its course instead of on its last voltage; 0: each command is held, as on an on-demand or hardware-timed single-point DAQ [s]
    # joints: []  # the joints of the simulated stage, one axis each (the sim driver's channels), as joint_trajectory_controller's joints; empty: the one joint joint_name. Several joints need the real-time loop (stage_driver), one ControlCycle each in one tick
    # coupling: []  # several joints: the cross-talk between axes, row-major, coupling[i*N + j] the share of axis j's displacement that axis i's position and sensor show (a flexure XYZ stage: 0.01-0.03); its diagonal 0; empty: none
    thread_priority: 0  # real time: SCHED_FIFO priority of the process (1..99); 0 leaves the scheduler alone. Refused with one log line where the system does not permit it
    cpu_affinity: ''  # real time: CPUs to pin the process to, comma-separated (e.g. '1'); empty: all. Refused with one log line where not permitted

/**/trajectory_publisher:
  ros__parameters:
    joint_name: piezo  # joint name in JointState/JointTrajectory messages; messages for another joint are ignored
    fs: 2500.0  # sample rate of the loop [Hz]
    qos_reliability: reliable  # reliability of the loop topics (position, voltage, setpoint); 'reliable' with depth 1 still gives the newest sample and lets default-QoS tools (echo, bag) connect
    qos_depth: 1  # history depth (KEEP_LAST) of the loop topics; 1 = newest sample only, no backlog
    diagnostics_period: 1.0  # period of /diagnostics [s]
    waypoints: [5.0e-06, 3.5e-05, 5.0e-06]  # positions the quintic segments join [m]
    move_durations: [0.051, 0.051]  # duration of each move (one fewer than waypoints) [s]
    dwells: [0.1, 0.2, 0.2]  # hold at each waypoint before the move leaving it; the last one after the final move [s]
    velocities: [0.0, 0.0, 0.0]  # velocity at each waypoint [m/s]
    accelerations: [0.0, 0.0, 0.0]  # acceleration at each waypoint [m/s^2]
    cycles: 1  # times the pattern is run (one cycle is built; 10^9 cycles of the paper pattern are 19 years); a cycle repeated lasts at least one sample (1/fs)
    start_time: 0.0  # time (clock of the node) the trajectory starts at; at most 1e8 s (3 years), so that its stamps fit builtin_interfaces/Time [s]
    # joints: []  # the joints the trajectory is sent for, each the same points, in one JointTrajectory (a controller of several joints); empty: the one joint joint_name
    autostart: true  # real time only: start the trajectory as soon as a reader of setpoint matches (true), or only at ~/restart (false: a run that a recorder, an operator or a test harness starts once everything is connected, so that the reference never jumps from a first start to a restart)
    lead_samples: 0  # use_sim_time only: on /clock t, publish the points up to t + lead_samples/fs as well, each stamped with its own time, so that a lockstep controller already holds the setpoint when the sample comes and a step is only the plant-controller round trip. Assumes /clock advances by 1/fs per tick; the point of any other tick (first, repeated, earlier, off the grid) is published at once and the lead restarts from it. The reader needs a setpoint backlog (the controller keeps one in sim time); 0: one point per tick, for the tick
    points_per_message: 1  # use_sim_time only: the points sent ahead go out once this many are owed, together in one message (point i at header.stamp + time_from_start), so the controller takes one message per that many samples instead of one per sample; at most lead_samples + 1, and the points up to t + (lead_samples - points_per_message + 1)/fs are out after each tick. The points of a first, repeated or off-grid tick are always one message

/**/robust_adaptive_controller:
  ros__parameters:
    joint_name: piezo  # joint name in JointState/JointTrajectory messages; messages for another joint are ignored
    fs: 2500.0  # sample rate of the loop [Hz]
    qos_reliability: reliable  # reliability of the loop topics (position, voltage, setpoint); 'reliable' with depth 1 still gives the newest sample and lets default-QoS tools (echo, bag) connect
    qos_depth: 1  # history depth (KEEP_LAST) of the loop topics; 1 = newest sample only, no backlog
    diagnostics_period: 1.0  # period of /diagnostics [s]
    controller_type: robust_adaptive  # 'robust_adaptive': the paper's law (eq. 46); 'pid': the control_toolbox-style PID baseline (pid_* parameters; same topics, ~/state with the PID's terms)
    k_p: 5000.0  # proportional gain, eq. 18/46 [V/m]
    k_v: 200.0  # derivative gain, eq. 18/46 [V s/m]
    K_inv: [650000.0, 650000.0, 650000.0, 650000.0]  # diagonal of the adaptation gain K^-1 for [m*, b, k, v_dc], eq. 13 [V s^4/m^3, V s^2/m^3, V/m^3, V/m]
    epsilon: 1.0e-06  # epsilon of the special function rho, eq. 3 [m]
    alpha: 0.01  # alpha of the switching function sigma, eq. 14 [m/s]
    m_eq: 0.1  # m_eq of eqs. 7 and 18/46 [V s^2/m]
    boundary_layer: 0.16  # boundary layer thickness Delta, eq. 45 [m/s]
    delta_v_hd: 30.0  # bound on hysteresis + disturbance, eq. 16 [V]
    epsilon_robust: 1.0  # positive scalar epsilon of eq. 20 [V]
    d: 31.0  # robust gain, must be >= delta_v_hd + epsilon_robust (eq. 20) [V]
    k_s: 150.0  # switching-function gain, eq. 18/46 [V s/m]
    f_e: 0.0  # known external-load term f_e, eq. 18/46 [V]
    phi_hat_0: [0.0, 0.0, 0.0, 0.0]  # initial estimate phi_hat(0) = [m*, b, k, v_dc], eq. 12 [V s^2/m, V s/m, V/m, V]
    switching: sat  # 'sat': boundary-layer law eq. 46; 'sign': eq. 18
    v_min: -20.0  # lower output limit (amplifier range) [V]
    v_max: 120.0  # upper output limit (amplifier range) [V]
    anti_windup: true  # freeze adaptation while the output is saturated in the direction the update would deepen
    phi_hat_min: [-1000.0, -1000000.0, -1000000000.0, -1000.0]  # lower projection bounds of phi_hat
    phi_hat_max: [1000.0, 1000000.0, 1000000000.0, 1000.0]  # upper projection bounds of phi_hat
    adaptation: true  # ablation switch: false freezes phi_hat (K^-1 = 0)
    max_adaptation_step: 0.0008  # the longest sample interval the adaptation (eq. 13) integrates over: after missed samples phi_hat moves by this step only, frozen over the rest of the gap (the rectangle rule would extrapolate the last sigma over all of it); a late tick (late_tick_rules) integrates at most one period anyway. At least 1/fs; 0: no limit [s]
    robust: true  # ablation switch: false removes the d term (d = 0)
    m_hat: 0.105  # nominal mass of the stage (eq. 2, volt units): the (32)/(34) stability check and the late-tick course [V s^2/m]
    b_hat: 3000.0  # nominal damping of the stage: the stability check and the late-tick course [V s/m]
    k_hat: 2000000.0  # nominal stiffness of the stage: the stability check, the late-tick course and the late-tick adaptation step [V/m]
    late_tick_rules: true  # a sample more than 1.5 periods after the last (a late tick: a starved host, lost positions): the error-driven terms scaled to one on-time tick's impulse, eq. 13 over at most one period, phi_hat_dc on the nominal stage's course (doc/realtime.md); false: every step as printed, however late
    velocity_estimator: backward_difference  # velocity estimator feeding e_p_dot
    velocity_cutoff_hz: 500.0  # cut-off of 'filtered_difference' [Hz]
    alpha_beta: [0.5, 0.1]  # (alpha, beta) gains of the 'alpha_beta' estimator
    pid_p: 0.0  # PID proportional gain on error = x_d - x [V/m]
    pid_i: 100000000.0  # PID integral gain (i_term += dt * pid_i * error) [V/(m s)]
    pid_d: 0.0  # PID derivative gain on x_d_dot - x_dot_hat [V s/m]
    pid_anti_windup: conditional  # PID anti-windup strategy
    pid_tracking_time_constant: 0.0  # back_calculation tracking time constant; 0 = sqrt(pid_d/pid_i) (pid_p/pid_i if pid_d = 0) [s]
    pid_i_clamp_min: -20.0  # lower bound of the integral term (<= pid_i_clamp_max) [V]
    pid_i_clamp_max: 120.0  # upper bound of the integral term [V]
    pid_ff_velocity: 0.0  # feed-forward gain of x_d_dot (0 = off) [V s/m]
    pid_ff_acceleration: 0.0  # feed-forward gain of x_d_ddot (0 = off) [V s^2/m]
    pid_velocity_estimator: filtered_difference  # velocity estimator of the derivative term
    pid_velocity_cutoff_hz: 500.0  # cut-off of 'filtered_difference' for the derivative [Hz]
    pid_alpha_beta: [0.5, 0.1]  # (alpha, beta) of the 'alpha_beta' estimator
    # joints: []  # the joints this controller drives, as joint_trajectory_controller's joints; empty: the one joint joint_name. Several joints need the real-time loop (stage_driver), one ControlCycle each in one tick
    allow_partial_joints_goal: false  # a setpoint may name fewer than all joints (the others keep their reference), as joint_trajectory_controller's; false: such a setpoint is refused whole, with its reason
    position_min: 0.0  # travel limit, lower end: a setpoint point below it is refused whole (the stage stays where it was); a measured position below it for position_limit_timeout is a fault (safe state, ERROR). Default: the simulated stage's sensor range [m]
    position_max: 4.5e-05  # travel limit, upper end (as position_min) [m]
    position_limit_timeout: 0.01  # a measured position outside [position_min, position_max] for longer than this is a fault: the safe state (every joint of the loop) and ERROR on /diagnostics [s]
    safe_voltage: 0.0  # voltage published when disabled or in the safe state [V]
    sensor_timeout: 0.004  # no position for this long: hold -- the last output stays, adaptation and integration are frozen, no jump; the first sample back is computed frozen, then the law continues bumplessly [s]
    safe_timeout: 0.5  # no position for this long (longer than sensor_timeout): safe state -- the output ramps from the held voltage to safe_voltage at safe_ramp_rate, ERROR on /diagnostics [s]
    safe_ramp_rate: 1000.0  # slew limit of the ramp to safe_voltage in the safe state [V/s]
    state_publish_rate: 50.0  # real time: rate of ~/state (as joint_trajectory_controller's, whose default is 50 Hz), every round(fs/rate)-th computed sample; >= fs: every sample (what bench.replay needs). Lockstep always publishes every sample [Hz]
    setpoint_timeout: 0.1  # no setpoint for this long holds the last position with zero velocity and acceleration [s]
    bumpless_start: true  # real time: the first output is safe_voltage (what a plant whose commands stopped ramps to) and the controller continues from it bumplessly, so a restarted controller takes over without a jump; false: the first output is the fresh controller's. Lockstep always starts fresh (it reproduces the in-process loop)
    clock_from_position: false  # use_sim_time only: the node clock follows the stamp of each accepted position sample instead of /clock. A lockstep plant publishes /clock = the stamp of the sample it sends, so the time is the same and the step has one message fewer; the sensor_timeout watchdog then sees time pass only while samples come (in lockstep the plant's lockstep_timeout reports a stalled loop). Off: rclpy's /clock time source
    thread_priority: 0  # real time: SCHED_FIFO priority of the real-time loop's thread with a stage_driver (that thread only), the process's otherwise (1..99); 0 leaves the scheduler alone. Refused with one log line where the system does not permit it
    cpu_affinity: ''  # real time: CPUs to pin the real-time loop's thread with a stage_driver (that thread only), the process's otherwise to, comma-separated (e.g. '1'); empty: all. Refused with one log line where not permitted
    stage_driver: ''  # '' : the loop closes over the position and voltage topics (a plant in another process, lockstep); a name: run read -> update -> write in a real-time thread of this process with that stage driver (Python entry-point group piezo_control.stage_drivers; 'sim': the simulated stage, its parameters on a piezo_plant parameter node beside the controller)
    loop_process: true  # stage_driver: run the loop in a process of its own, its samples in shared memory (it then shares no interpreter lock with the ROS side: a callback cannot make a tick late); false: a thread of this process
    lock_memory: false  # stage_driver: lock the process's memory (mlockall), as ros2_control's lock_memory; refused with one log line where not permitted
    spin_before_deadline: 0.0  # stage_driver: the loop thread sleeps until this long before each deadline and spins the rest (a tighter tick for a core's worth of CPU) [s]
    loop_publish_rate: 50.0  # stage_driver: rate of the live views position and voltage (the newest sample) and of the ~/samples batches (every sample since the last batch, for the record) [Hz]
    record_samples: true  # stage_driver: publish every sample on ~/samples (std_msgs/Float64MultiArray, one row per sample, the columns of piezo_control.realtime.handover.SAMPLE_FIELDS)
    late_tick_warn_rate: 5.0  # stage_driver: the host is starving the loop -- WARN on /diagnostics, one log line as it starts and one as it ends -- while more ticks than this per second wake more than a period after their deadline, over the last second of the loop's grid; it ends when that rate falls to half of this. 5/s is 0.2 % of the ticks at 2.5 kHz, what the quiet-host goal allows (BENCHMARKS.md: ticks within one period >= 99.8 %) [1/s]
    late_tick_error: 0.01  # stage_driver: a tick that wakes later than this after its deadline is a stall: counted (stalls on /diagnostics) and ERROR on /diagnostics from then until ~/reset, as PR2's EtherCAT driver latches its late cycles. The default is 2.5 sensor_timeouts (a tick later than sensor_timeout is already a hold) and above the longest ticks of the quiet-host runs of BENCHMARKS.md. At least 1/fs [s]

/**/recorder:
  ros__parameters:
    topics: [position, setpoint, voltage, robust_adaptive_controller/state, piezo_plant/ground_truth, /diagnostics]  # topics to record; relative names resolve in the recorder's namespace
    output: ''  # bag folder to create (must not exist; parents are created); empty: rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory
    discovery_period: 0.1  # how often the graph is polled for topics not yet recorded [s]
    qos_depth: 10000  # subscription history depth (KEEP_LAST): the backlog a lagging recorder absorbs without losing a message (4 s of a 2.5 kHz topic)
    nice: 10  # add this to the nice value of the recorder's Python threads (executor, bag writer; not the middleware's receive threads) so that on a busy machine the loop gets the CPU first; the deep queues (qos_depth) absorb the delay and the recorder catches up while the loop waits (0: leave it)
    nice_middleware: false  # lower the middleware's threads (its receive threads) by 'nice' too: the loop gets the CPU first even for receiving; safe only where the writers keep a deep history (lockstep: 10000 samples), since a receive thread that falls behind a KEEP_LAST 1 writer (real time) loses samples
    poll_period: 0.005  # the recording thread takes the queued messages of every topic and writes them this often [s]
    drain_timeout: 5.0  # on SIGINT/SIGTERM, the longest the recorder keeps taking the messages still on their way (its backlog) before it closes the bag; it stops as soon as nothing came for 0.1 s [s]
    flush_period: 0.5  # the recording thread ends the chunk, writes it and fsyncs the file at least this often: what a SIGKILL or a power loss can lose (rosbag2 bounds it with --max-cache-size); `reindex BAG` recovers the rest [s]
    max_bag_size: 0  # split the bag: a new file (NAME_1.mcap, NAME_2.mcap, ...) once the current one holds this many bytes, as ros2 bag record --max-bag-size (0: no split by size) [B]
    max_bag_duration: 0.0  # split the bag: a new file once a message's stamp is this far past the file's first, as ros2 bag record --max-bag-duration (0: no split by duration) [s]
    compression: zstd  # chunk compression of the MCAP files (rosbag2_storage_mcap's storage config 'compression'); zstd writes the smallest files for a little more CPU per message (BENCHMARKS.md, Recording)
    chunk_size: 786432  # a chunk is ended once it holds this many bytes uncompressed (rosbag2_storage_mcap's 'chunkSize'), or at the latest every flush_period [B]
