# expect: top level | a mapping of sections
- geometry
- timing
