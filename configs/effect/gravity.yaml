# any gravity vector in ground (m/s^2)
name: gravity
vector: [0.0, -9.80665, 0.0]
with: []
