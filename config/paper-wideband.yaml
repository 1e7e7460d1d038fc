# The paper's scenario (config/paper.yaml) with the exposure limit held across a 400 MHz
# OFDM band around the 30 GHz carrier: [29.8, 30.2] GHz. The basis spans the LER's steering
# vectors at 29 frequencies of the band (chosen from the geometry: docs/wideband.md), and
# every precoder is certified on the whole band, not only at the carrier.
access_points:
  ap-wall:
    unit: wavelength
    frequency_hz: 30.0e9
    band: {bandwidth_hz: 400.0e6}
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
