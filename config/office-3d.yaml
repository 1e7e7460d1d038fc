# A 3-D example in metres: a 32 x 32 planar array (half-wavelength spacing, 17 cm square)
# on a wall at 28 GHz, 2.2 m above the floor, and a desk volume to protect: the space a
# seated person's head and chest occupy, 0.5 m by 0.8 m over a desk, between 0.9 m and
# 1.4 m above the floor, 3 m into the room. Sampled every 2.5 cm (2.3 wavelengths):
# Q = 21 x 33 x 21 = 14,553. The room is in the array's near field (Rayleigh distance
# 2 D^2 / lambda = 5.4 m for the 17 cm aperture), so beams can be focused in range.
access_points:
  ap-wall-28g:
    unit: m
    frequency_hz: 28.0e9
    array:
      kind: upa
      rows: 32
      columns: 32
      spacing: 0.5
      plane: yz          # columns along y, rows along z: a panel on the wall x = 0
      center: [0.0, 0.0, 2.2]
lers:
  desk:
    access_point: ap-wall-28g
    regions:
      - {kind: box, x: [3.0, 3.5], y: [-0.4, 0.4], z: [0.9, 1.4]}
    sampling_step: 0.025
    threshold_db: -60
