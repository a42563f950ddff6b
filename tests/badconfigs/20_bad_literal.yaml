# expect: historian.synchronous
historian:
  synchronous: OFF_PLEASE
