# Design decisions and the measurements behind them, rendered into docs/performance.md by
# `tileloc perf doc`. `measured` may cite a saved run as {result-name:dotted.field[:format]};
# `history` keeps figures an earlier version recorded (dated), which no saved run reproduces.

# The columns of each benchmark's table (dotted fields of its result); default: its first scalars.
columns:
  bench localizer: [median_us, p99_us, median_us_16, baseline_codac_median_us, ratio_baseline_over_ours]
  bench vision:
    [primary.median_ms, primary.p99_ms, primary.median_pos_err_px, primary.bound_violations, hough.median_ms, speed_ratio]
  bench sim: [real_time_factor, full.ms_per_frame_wall, sim_only.real_time_factor, duration_s, runs, record_ratio, record_cpu_ratio]
  bench sweep:
    [one_run.sim_s_per_wall_s, sweep.sim_s_per_wall_s, speedup, efficiency, cpu_efficiency, workers, duration_s]
  sim --fast:
    [enclosure_rate, median_width_mm, rms_error_mm, lost_fraction, dead_reckoning_rms_error_mm, tracking_rms_mm, real_time_factor]

decisions:
  - decision: "The localizer's own interval predict+contract step, not codac contractors."
    measured: >-
      One step takes {bench-localizer:median_us:.0f} µs median against
      {bench-localizer:baseline_codac_median_us:.0f} µs for the same step built from codac's
      CtcInverse/CtcUnion ({bench-localizer:ratio_baseline_over_ours:.1f}×); codac stays the
      reference the property tests compare against.
    history: "one step 50 µs median, 8× faster than the codac build."
    history_date: 2026-12-16

  - decision: "The primary vision (structure tensor, folded gradient energy, robust fit), with Hough kept as a baseline."
    measured: >-
      {bench-vision:primary.median_ms:.2f} ms per 640×480 frame against Hough's
      {bench-vision:hough.median_ms:.1f} ms ({bench-vision:speed_ratio:.0f}× faster), median position
      error {bench-vision:primary.median_pos_err_px:.3f} px, {bench-vision:primary.bound_violations}
      bound violations.
    history: "36–38× faster than Hough, 0.036 px median error, no bound violation in 2400 frames."
    history_date: 2026-12-16

  - decision: "The vision's fold, fit and orientation sums are compiled (numba, tileloc/vision_kernels.py)."
    measured: >-
      As NumPy and OpenCV they were ~60 calls on small arrays and ~15 passes over the rotated frame;
      after a 30 ms gap (real time) every NumPy call comes in cold, a compiled loop does not.
      Today {bench-vision:primary.median_ms:.2f} ms a frame back to back.
    history: >-
      back to back ~0.95 ms a frame instead of ~1.45; after a 30 ms sleep 1.7–2.0 ms instead of
      2.7–3.1; real-time frame → estimate 3.8–4.3 ms median, 6.8–9.7 ms p99, from 5.9–8.2 and 9.8–20.5.
    history_date: 2026-12-16

  - decision: "The orientation sums run as three loops a row (derivatives, terms, sums), bit for bit the same result."
    history: "97 µs against 141–145; with `fastmath` reassociation instead, slower (207–239 µs)."
    history_date: 2026-12-16

  - decision: "Wheel speeds from the Roboteqs' TPDO1 where they send it (`roboteq.feedback: auto`), SDO queries otherwise."
    history: >-
      per 10 ms the bus carries 2 TPDOs instead of 8 query frames; CAN emulator and driver ~0.63 ms a
      frame against ~0.86; fast mode 3.13 against 3.38 ms a frame (6 interleaved pairs of 30 s runs);
      estimates bit for bit the same.
    history_date: 2026-12-16

  - decision: "An unchanged motor command is repeated at `can.rate_hz` (20 Hz), a changed one goes out at the next poll."
    history: >-
      with odometry at 100 Hz the bus carries 9.6 frames every 10 ms instead of 16 under the former
      fixed 100 Hz cycle; 3.28–3.50 ms a frame against 3.52–3.80.
    history_date: 2026-12-16

  - decision: "Node processes keep their freed memory (glibc trim and mmap thresholds raised, `keep_freed_memory`)."
    history: >-
      a frame's 300 KB arrays had cost the localizer ~700 page faults a frame; real-time latency was
      8.6 ms median and 14.8–17.6 ms p99 before this and the collector freeze below.
    history_date: 2026-12-16

  - decision: "Node processes freeze their start-up objects out of the garbage collector."
    history: "full collections had paused the localizer for 56–77 ms; a larger collector threshold gained nothing (~0.04 ms a frame)."
    history_date: 2026-12-16

  - decision: "In real time the simulator wakes precisely (the last 2 ms of a wait a blocking nanosleep) and runs niced (`sim.nice` 10)."
    history: >-
      asyncio waits in whole milliseconds, rounded up, and every frame went out up to 1 ms late;
      niced, the world yields the shared cores to the nodes it feeds: localizer latency p99 1.5–2.5 ms better.
    history_date: 2026-12-16

  - decision: "The localizer's SCHED_FIFO (`localizer.realtime_priority`) is off by default."
    history: >-
      30 s sims at priority 10: latency p99 7.8–11.4 ms against 9.8–20.5; but on two shared cores it
      also held up the odometry backlog after a link loss.
    history_date: 2026-12-16

  - decision: "Fast mode keeps OpenCV's worker thread polling between parallel loops (`OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER`)."
    measured: >-
      The lockstep calls OpenCV one call at a time, and waking a sleeping worker costs the render's
      warp more than the polling does. Fast mode today: {bench-sim:real_time_factor}× real time,
      {bench-sim:full.ms_per_frame_wall} ms a frame.
    history: "the warp 430–600 µs after 3 ms of other work against 355–415 polling; 3.25 ms a frame median against 3.50 (8 pairs of 20 s runs)."
    history_date: 2026-12-16

  - decision: "The simulator's defocus is blurred into the floor texture once, not into every frame."
    history: "a Gaussian blur commutes with a similarity warp, so the per-frame 7-tap blur (0.45 ms) is gone."
    history_date: 2026-12-16

  - decision: "Not taken: the vision, the localizer or the render on another thread or process."
    history: >-
      vision on a helper process 3.39 against 3.49 ms a frame (not worth a second process); the
      localizer on a thread 4.0–5.3 against 3.7–4.2 serial (it waits for the GIL); the render on a
      thread 4.9–6.9 ms a frame; the fold over two OpenMP threads 15 ms a frame in a run (its threads
      against OpenCV's).
    history_date: 2026-12-16

  - decision: "Not taken: a coarser vision resolution, a uint8 texture, a compiled warp, a second SDO server."
    history: >-
      a 40 px tile period instead of 60 breaks the bounds (errors up to 1.45×); a uint8 texture
      0.67–0.74 ms against 0.76–0.77 for a quantised image; a compiled warp 2.2 ms against OpenCV's
      0.57; answering the cycle's SDOs in the emulator saves 0.1 ms a frame.
    history_date: 2026-12-16

  - decision: "The accuracy the defaults give, in fast mode."
    measured: >-
      120 s default scenario, seed 0: enclosure {sim-fast-120:enclosure_rate}, median set width
      {sim-fast-120:median_width_mm:.2f} mm, rms error {sim-fast-120:rms_error_mm:.3f} mm, dead
      reckoning {sim-fast-120:dead_reckoning_rms_error_mm:.1f} mm.
    history: "600 s default scenario 1.0, 3.48 mm, 0.085 mm, dead reckoning 23.3 mm; 300 s harsh 1.0, 7.35 mm, 0.198 mm, 64.0 mm."
    history_date: 2026-12-16

  - decision: "Odometry is published with a cache (zenoh-ext AdvancedPublisher) and the localizer subscribes with recovery."
    history: >-
      `tileloc faults`: after a router restart the clients reconnect in ~0.4 s and track again at once
      (the outage's odometry recovered from the driver's cache); re-lock after a 3 s link loss
      0.04–0.08 s; a killed localizer back 0.6 s later (supervisor restart), tracking at once.
    history_date: 2026-12-16

  - decision: "The CAN driver dates readings by the bus's receive time and sends the deadman's zeros before reading a backlog; its hold is `can.deadman_s` − 80 ms."
    history: >-
      on a real vcan0 in a VM under a host CPU hog, 178–214 ms from the last command to zeros (bound
      250 ms); in the VM without KVM zeros came 6–74 ms after the hold, so a 50 ms margin was not enough.
    history_date: 2026-12-16

  - decision: "`tileloc sim --record` keeps every 10th camera frame by default."
    history: "a 640×480 PNG frame of the sim is ~200 kB; JPEG (`--record-image-format jpeg`) ~10× smaller."
    history_date: 2026-12-16

  - decision: "The compass's `latency_s` default is 30 ms."
    history: "the CAN driver stamps SBG frames at its 200 Hz tick, behind the device's cycle; `tileloc faults` saw more than 10 ms in real time at 1.3 rad/s turns."
    history_date: 2026-12-16

  - decision: "`tileloc sweep` runs each seed as a process of its own on Dask distributed, one worker per core with one OpenCV thread."
    measured: >-
      {bench-sweep:workers} workers gave {bench-sweep:sweep.sim_s_per_wall_s:.2f} simulated s per wall s
      against {bench-sweep:one_run.sim_s_per_wall_s:.2f} for a lone run ({bench-sweep:speedup:.2f}×, on a
      shared machine); a worker's run does {bench-sweep:cpu_efficiency:.2f}× the lone run's simulated
      seconds per CPU second, so a machine's throughput is its free cores times that.
    history: "2 workers on the shared 2-core machine: 4.92 against 3.25 simulated s per wall s (1.54×), CPU efficiency 1.22."
    history_date: 2026-12-17
