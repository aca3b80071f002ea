# Placeholder speed preset (--preset fast); the SLAM pipeline's owner tunes these numbers.
tracking:
  iters: 10
  rays: 512
mapping:
  iters: 5
  rays: 1024
  every: 2
