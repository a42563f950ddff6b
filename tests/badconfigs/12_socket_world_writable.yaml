# expect: operator.socket_mode
operator:
  socket_mode: 0666
