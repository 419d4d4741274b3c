# effects combine: the limp on the 30 degree slope
name: injury
strength: 0.2
side: right
muscles: []
pattern: null
with:
  - {name: slope, angle_deg: 30.0, direction: [1.0, 0.0, 0.0]}
