# A large coin world for benchmarks (bench/coinworld_scale.py): 9×9, 16 coins of four kinds,
# collect any 7 within 50 steps: 1,183,861 reachable states.
kind: coinworld
name: coins-9x9-16
grid:
  - "........."
  - ".Q..P..D."
  - "..N...Q.."
  - "D.......N"
  - ".P..B..P."
  - "Q.......D"
  - "..N...Q.."
  - ".D..P..N."
  - "........."
coins:
  P: {name: penny, value: 1}
  N: {name: nickel, value: 5}
  D: {name: dime, value: 10}
  Q: {name: quarter, value: 25}
n_coins: 7
horizon: 50
