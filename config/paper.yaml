# The scenario of the paper (Section IV): a vertical ULA of 1000 half-wavelength
# spaced antennas at the origin, a 500 x 500 wavelength LER 2000 wavelengths away,
# sampled every 5 wavelengths (Q = 101 x 101 = 10201), threshold -80 dB.
# At 30 GHz: a 5 m array, a 25 m^2 room 20 m away.
access_points:
  ap-wall:
    unit: wavelength
    frequency_hz: 30.0e9
    array:
      kind: ula
      elements: 1000
      spacing: 0.5
      axis: y
      center: [0, 0]
lers:
  room-a:
    access_point: ap-wall
    regions:
      - {kind: rectangle, x: [2000, 2500], y: [0, 500]}
    sampling_step: 5
    threshold_db: -80
