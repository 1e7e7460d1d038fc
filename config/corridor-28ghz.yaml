# A 28 GHz access point with a 256-element half-wavelength ULA (1.37 m) on a wall, and a
# corridor-shaped LER in front of it: 6 m long and 1.2 m wide, 3-9 m away, sampled every
# 5 cm (Q = 121 x 25 = 3025), limit -40 dB. A user between the array and the corridor
# (e.g. [1.5, 0.8]) is in the LER's shadow, where DoSP loses it (bench.auto_gap, docs/auto.md).
access_points:
  ap-corridor:
    unit: m
    frequency_hz: 28.0e9
    array:
      kind: ula
      elements: 256
      spacing: 0.5
      axis: y
      center: [0, 0]
lers:
  corridor:
    access_point: ap-corridor
    regions:
      - {kind: rectangle, x: [3.0, 9.0], y: [0.4, 1.6]}
    sampling_step: 0.05
    threshold_db: -40
