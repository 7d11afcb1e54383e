# The thesis sample environment (figure 3.6, table 3.1).
kind: coinworld
name: thesis-sample
grid: ["#Q#", "NBQ", "#D#"]
coins: {Q: {name: quarter, value: 25}, D: {name: dime, value: 10}, N: {name: nickel, value: 5}}
n_coins: 2          # optional: default all coins
horizon: 4          # optional: default the fewest steps that complete the task
stay_penalty: -1    # optional
terminal_reward: 100  # optional
slip: 0             # optional
