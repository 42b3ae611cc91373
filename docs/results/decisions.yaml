# Design decisions and the measurements behind them, rendered into docs/performance.md by
# `tileloc perf doc`. `measured` may cite a saved run as {result-name:dotted.field[:format]}.

# The columns of each benchmark's table (dotted fields of its result); default: its first scalars.
columns:
  bench localizer:
    [median_us, p99_us, median_us_16, p99_over_median_16, cpu_p99_over_median_16, baseline_codac_median_us, ratio_baseline_over_ours, kernels_cold_compile_s, load_1min.before]
  bench frame:
    [budget_median, budget_p99, hough_budget_median, primary.vision_ms.median, primary.localizer_ms.median, primary.messages_and_estimate_ms.median, load_1min.before]
  bench vision:
    [primary.median_ms, primary.p99_ms, primary.median_pos_err_px, primary.bound_violations, hough.median_ms, speed_ratio]
  bench sim: [real_time_factor, full.ms_per_frame_wall, sim_only.real_time_factor, duration_s, runs, record_ratio, record_cpu_ratio]
  bench sweep:
    [workers_1.sim_s_per_wall_s, workers_2.sim_s_per_wall_s, speedup, cpu_efficiency, cores_free, workers_2.load_1min, one_run.sim_s_per_wall_s, duration_s]
  sim --fast:
    [enclosure_rate, median_width_mm, rms_error_mm, lost_fraction, dead_reckoning_rms_error_mm, tracking_rms_mm, real_time_factor]

decisions:
  - decision: "The localizer's own interval predict+contract step, not codac contractors."
    measured: >-
      One step takes {bench-localizer:median_us:.0f} µs median against
      {bench-localizer:baseline_codac_median_us:.0f} µs for the same step built from codac's
      CtcInverse/CtcUnion ({bench-localizer:ratio_baseline_over_ours:.1f}×); with 16 hypotheses the
      p99 is {bench-localizer:p99_over_median_16:.1f}× the median in wall time,
      {bench-localizer:cpu_p99_over_median_16:.1f}× in CPU time. codac stays the reference the
      property tests compare against.

  - decision: "The primary vision (structure tensor, folded gradient energy, robust fit), with Hough kept as a baseline."
    measured: >-
      {bench-vision:primary.median_ms:.2f} ms per 640×480 frame against Hough's
      {bench-vision:hough.median_ms:.1f} ms ({bench-vision:speed_ratio:.0f}× faster), median position
      error {bench-vision:primary.median_pos_err_px:.3f} px; unflagged frames beyond their bound:
      {bench-vision:primary.bound_violations}, of which
      {bench-vision:primary.bound_violations_outside_tolerances} on frames outside the tolerances.

  - decision: "The vision's fold, fit and orientation sums are compiled (numba, tileloc/vision/: fold.py, fit_kernels.py, evidence.py)."
    measured: >-
      As NumPy and OpenCV they were ~60 calls on small arrays and ~15 passes over the rotated frame;
      after a 30 ms gap (real time) every NumPy call comes in cold, a compiled loop does not.
      Today {bench-vision:primary.median_ms:.2f} ms a frame back to back.

  - decision: "The localizer's box loops (predict, contract, reduce, the cap's merges) are compiled (numba, tileloc/localizer_kernels.py), bit for bit the Python code's floats."
    measured: >-
      In Python the step's few dozen outward-rounded operations per box were spread evenly over
      prediction, contraction and reduction, each paying the interpreter. Compiled, one step takes
      {bench-localizer:median_us:.0f} µs ({bench-localizer:ratio_baseline_over_ours:.1f}× the codac
      step); the first process after an install spends {bench-localizer:kernels_cold_compile_s:.0f} s
      compiling them, later ones load them from numba's cache.

  - decision: "The orientation sums run as three loops a row (derivatives, terms, sums), bit for bit the same result."

  - decision: "Wheel speeds from the Roboteqs' TPDO1 where they send it (`roboteq.feedback: auto`), SDO queries otherwise."

  - decision: "An unchanged motor command is repeated at `can.rate_hz` (20 Hz), a changed one goes out at the next poll."

  - decision: "Node processes keep their freed memory (glibc trim and mmap thresholds raised, `keep_freed_memory`)."

  - decision: "Node processes freeze their start-up objects out of the garbage collector."

  - decision: "In real time the simulator wakes precisely (the last 2 ms of a wait a blocking nanosleep) and runs niced (`sim.nice` 10)."

  - decision: "The localizer's SCHED_FIFO (`localizer.realtime_priority`) is off by default."

  - decision: "Fast mode keeps OpenCV's worker thread polling between parallel loops (`OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER`)."
    measured: >-
      The lockstep calls OpenCV one call at a time, and waking a sleeping worker costs the render's
      warp more than the polling does. Fast mode today: {bench-sim:real_time_factor}× real time,
      {bench-sim:full.ms_per_frame_wall} ms a frame.

  - decision: "The simulator's defocus is blurred into the floor texture once, not into every frame."

  - decision: "Not taken: the vision, the localizer or the render on another thread or process."

  - decision: "Not taken: a coarser vision resolution, a uint8 texture, a compiled warp, a second SDO server."

  - decision: "The accuracy the defaults give, in fast mode."
    measured: >-
      120 s default scenario, seed 0: enclosure {sim-fast-120:enclosure_rate}, median set width
      {sim-fast-120:median_width_mm:.2f} mm, rms error {sim-fast-120:rms_error_mm:.3f} mm, dead
      reckoning {sim-fast-120:dead_reckoning_rms_error_mm:.1f} mm.

  - decision: "Odometry is published with a cache (zenoh-ext AdvancedPublisher) and the localizer subscribes with recovery."

  - decision: "The CAN driver dates readings by the bus's receive time and sends the deadman's zeros before reading a backlog; its hold is `can.deadman_s` − 80 ms."

  - decision: "`tileloc sim --record` keeps every 10th camera frame by default."

  - decision: "The compass's `latency_s` default is 30 ms."

  - decision: "`tileloc sweep` runs each seed as a process of its own on Dask distributed, one worker per core with one OpenCV thread."
    measured: >-
      2 workers gave {bench-sweep:workers_2.sim_s_per_wall_s:.2f} simulated s per wall s against
      {bench-sweep:workers_1.sim_s_per_wall_s:.2f} for 1 ({bench-sweep:speedup:.2f}×) with
      {bench-sweep:cores_free:.1f} of {bench-sweep:cores} cores free of other processes; a run on 2
      workers does {bench-sweep:cpu_efficiency:.2f}× the simulated seconds per CPU second of a run on 1.
