# weaker muscles: the paper's limp (§8.2) keeps the right leg at 1/5 of its peak force
name: injury
strength: 0.2             # fraction of the contractile (peak) force kept
side: right               # right | left | null
muscles: []               # and/or muscles by name
pattern: null             # and/or a regular expression on muscle names
with: []
