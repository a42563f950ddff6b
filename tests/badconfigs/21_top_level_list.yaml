# expect: <top level>
- plc
- loop
