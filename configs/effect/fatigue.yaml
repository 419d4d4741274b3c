# repetitions with muscle fatigue (§8.1): after each repetition predict the muscle forces (static
# optimisation), their activations, advance every muscle's fatigue state over the repetition and
# the rest, lower its peak force (eq. 20) and convert again
name: fatigue
repetitions: 50
rest: 0.0                    # s of rest between repetitions (recovery phase)
model: giat                  # giat (Appendix 3) | 3cc-r
criterion: crowninshield     # static optimisation criterion: crowninshield (Appendix 1) | activation-squared
save: [1, 20, 50]            # repetitions whose full outputs (motion, activations, ground) are kept, and always the last; all get a report line
with: []
