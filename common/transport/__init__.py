"""The transport layer: every Zenoh key (`keys`), the wire codec (`codec`: framing, array
encoding, field validators), every message schema (`messages`), the dropping and counting of
bad ones (`rejects`) and Zenoh sessions with their
publish / subscribe / query helpers (`bus`). Nothing above this package touches msgpack or
Zenoh key strings directly."""
