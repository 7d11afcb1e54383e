# Simulated participants for the thesis sample (prefeval simulate --teachers; thesis 3.1).
# Each entry: kind, participants, demonstrations (trajectories per set), optional name
# (participant id prefix) and the kind's options.
- kind: optimal            # π*, ties (Up = Right at the start) broken at random per participant
  participants: 10
  demonstrations: 1
- kind: thesis             # R̄: 5, 10 and 25 within 15 of each other are one value; prefer breaks the tie
  name: thesis-15
  participants: 5
  demonstrations: 1
  threshold: 15
  prefer: [dime, quarter, nickel]   # a dime and a quarter: α = 0.9, adaptable (thesis 3.3.1)
- kind: quits              # one coin back to base, then Stay (thesis 3.3.2): unadaptable
  participants: 5
  demonstrations: 1
  coins: 1
- kind: boltzmann          # π(a|s) ∝ exp(rationality · Q*(s, a))
  participants: 5
  demonstrations: 4
  rationality: 0.5
- kind: noisy              # a random action with probability mistake_rate; trajectories skipped
  participants: 5
  demonstrations: 4
  mistake_rate: 0.1
  skip_rate: 0.25
