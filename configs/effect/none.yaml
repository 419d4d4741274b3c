# no effect: the run stops after retargeting the captured motion (step 1)
name: none
with: []                  # further effects to combine, e.g. [{name: slope, angle_deg: 30}]
