# A rig file for the simulated rig (labkit's simulators). Copy it and change the ports, the
# syringe and the LED limits for your rig; `simulated: false` talks to the hardware.
name: simulated droplet-impact rig
simulated: true
dispenser:
  backend: grbl               # GRBL 1.1 stepper controller (or ne1000)
  port: /dev/ttyUSB0          # ignored while simulated: the simulator's sim:// port is used
  baudrate: 115200
  syringe:
    inner_diameter_mm: 4.61   # 1 mL glass syringe: 16.69 uL per mm of plunger travel
    travel_mm: 60
    max_flow_ul_s: 20
    push_direction: +Z        # the Z direction that pushes the plunger in (+Z or -Z: the wiring);
                              # with homing on ($22=1) it must point away from the home switch
  drop:
    step_ul: 0.2              # jog size while the pendant drop grows
    rate_ul_s: 5.0
    max_ul: 15                # no detachment after this much: stop and report
leds:
  port: /dev/ttyUSB1          # BNC 575 / Quantum Composers 9520
  fps: 7500                   # camera frame rate; duty = width x fps
  master: false               # false: T0 triggered by the camera's frame sync
  channels:
    red:   {channel: 1, width_us: 20, max_width_us: 50, max_duty: 0.5}
    green: {channel: 2, width_us: 20, max_width_us: 50, max_duty: 0.5}
    blue:  {channel: 3, width_us: 30, max_width_us: 60, max_duty: 0.5}
camera:
  export_folder: exports      # where the camera software writes its exports (relative to this file)
  mm_per_px: 0.02
  fps: 7500
  width: 320
  height: 256
  color: true
  settle_s: 0.2
  export_timeout_s: 120
  # frames: 110               # frames per export as armed on a real camera (checked when set);
                              # the simulated camera records simulation.frames
simulation:
  camera_mode: render         # render: ray-traced impacts; fast: analytic silhouettes (long test campaigns)
  frames: 110
  pre_trigger_frames: 50
  fall_height_mm: 25          # U0 = sqrt(2 g h) = 0.70 m/s
