# an elastic spring between a body point and a ground anchor (§8.1: the kicking ankle pulled down)
name: spring
body: talus_r
point: [0.0, 0.0, 0.0]        # on the body (body frame, m)
anchor: below_start           # [x, y, z] in ground, or below_start: on the ground under the point's first position
stiffness: 100.0              # N/m (a resistance band; 300 N/m leaves the kick infeasible)
rest_length: 0.0              # m
with: []
