# Absolute exposure in a hospital ward, in metres and W/m^2: a 28 GHz panel of 16 x 16
# half-wavelength-spaced elements (8.6 cm square) on the wall x = 0, 2.0 m above the floor,
# radiating 1 W in all into the room (cosine elements facing +x: nothing behind the wall),
# serves the room while the bed by the window (2 m x 0.9 m, from the mattress at 0.5 m to
# 1.1 m above the floor) is held below 10 mW/m^2 (-20 dBW/m^2), a thousandth of the
# ICNIRP 2020 general-public reference level above 2 GHz (10 W/m^2). Free space only: no
# walls, floor or bodies reflect here (docs/exposure.md).
access_points:
  ap-ward:
    unit: m
    frequency_hz: 28.0e9
    propagation: spherical
    tx_power_w: 1.0
    element: {pattern: cosine, exponent: 1.0, normal: [1, 0, 0]}
    array:
      kind: upa
      rows: 16
      columns: 16
      spacing: 0.5
      plane: yz
      center: [0.0, 0.0, 2.0]
lers:
  bed:
    access_point: ap-ward
    regions:
      - {kind: box, x: [2.5, 4.5], y: [0.6, 1.5], z: [0.5, 1.1]}
    sampling_step: 0.05
    limit_w_per_m2: 0.01
