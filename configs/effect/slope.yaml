# walking up a slope (§8.2): gravity rotated so the ground rises along the walking direction
name: slope
angle_deg: 30.0
direction: [1.0, 0.0, 0.0]   # walking direction in ground (uphill that way)
with: []
