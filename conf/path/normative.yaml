# Normative sagittal hip and knee angles (degrees, 0 % = heel strike), free walking speed,
# Schwartz et al. 2008 (J Biomech 41:1639): five-harmonic Fourier fit, within 0.2° RMS.
name: normative
source: fourier
fourier:
  hip:
    a0: 18.45
    a: [20.87, -3.14, -0.10, -0.10, -0.27]
    b: [-3.19, -1.54, 1.62, -0.09, 0.27]
  knee:
    a0: 22.87
    a: [-1.91, -13.63, -0.70, -0.87, -0.54]
    b: [-18.75, 7.00, 4.31, 0.63, 0.73]
# Number of points the closed path is discretised into (uniform in gait phase).
points: 1000
# Plausible degrees (checked before the comfort adjustments): each joint spans at least
# this much (this path: 42.5° hip, 54.9° knee), no angle passes ±max_abs_angle_deg.
min_range_of_motion_deg: {hip: 5.0, knee: 5.0}
max_abs_angle_deg: 180.0
# Comfort adjustments: angle = scale * angle + offset (degrees), per joint.
offset_deg: {hip: 0.0, knee: 0.0}
scale: {hip: 1.0, knee: 1.0}
