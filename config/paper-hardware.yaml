# The paper's scenario on a real radio: 6-bit phase shifters, 0.5 dB attenuator steps over
# 31 dB, and a residual calibration error of 1 degree and 0.2 dB rms per element, the limit
# held with probability 0.999 (docs/hardware.md). room-a keeps the paper's -80 dB: below this
# radio's calibration floor (about -47 dB), so every answer is backed off and says so;
# room-a-45 holds -45 dB, which this radio can hold at full power.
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
    hardware:
      phase_bits: 6
      gain: {step_db: 0.5, range_db: 31}
      calibration: {phase_rms_deg: 1.0, gain_rms_db: 0.2}
      confidence: 0.999
lers:
  room-a:
    access_point: ap-wall
    regions:
      - {kind: rectangle, x: [2000, 2500], y: [0, 500]}
    sampling_step: 5
    threshold_db: -80
  room-a-45:
    access_point: ap-wall
    regions:
      - {kind: rectangle, x: [2000, 2500], y: [0, 500]}
    sampling_step: 5
    threshold_db: -45
