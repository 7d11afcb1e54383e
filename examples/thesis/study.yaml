# The thesis sample study (chapter 3): participants knew the reward.
name: thesis-sample
description: thesis figure 3.6 coin world, participants of sections 3.3.1-3.3.2
environment: environment.yaml   # relative to this file; a spec may also be given inline
reward_observability: full      # full | partial | unknown
# Optional: beta (a fixed threshold), score (ratio | normalized), pad_with_stay,
# solver (value_iteration | q_learning), q_learning: {...}, irl: {...}
