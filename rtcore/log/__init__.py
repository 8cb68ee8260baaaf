"""MCAP logging of every cycle, off the control thread: shared-memory rings + a writer process.

The control thread's side (``McapRecorder``) costs one row copy and a counter store per
cycle: ``put(row)`` writes the loop's flat float64 row (``rtcore.records.RecordLayout``)
into a preallocated ring in shared memory and publishes the new write count. A writer
**process** drains the rings, encodes the messages and writes the MCAP file (zstd chunks
of ``chunk_bytes``), so neither a chunk flush nor the writer's Python work (the GIL) ever
stalls the loop. Each ring is single producer / single consumer with monotonically
increasing write and read counters; when a ring is full the item is dropped and counted
(the sequence numbers of ``/rtcore/cycle`` show the gap), unless the recorder is
``lossless`` (lockstep simulation: nothing is real time, so the loop waits for space and
the record count equals the cycle count).

Channels (every one in a schema a viewer decodes without a plugin; docs/logging.md):

``/rtcore/cycle``   JSON + JSON Schema: one message per cycle, every record column by name
                    (NaN as null); message ``sequence`` = the ``seq`` column.
``/joint_states``   ROS 2 ``sensor_msgs/msg/JointState`` (CDR): measured q, estimated q',
                    actual torque, per cycle.
``/rtcore/events``  JSON: run start / end, safe stops, supervisor decisions, alarms, drops,
                    whatever ``event(kind, **fields)`` is given.
``/rtcore/can``     JSON: raw CAN frames (``put_frame``), only when on a bus.
``/rtcore/timing``  JSON: once per ``timing_interval_s`` of loop time, wake-up latency and
                    per-task time percentiles, overruns, drops in that window.

Metadata records: ``rtcore.software`` (version, git describe), ``rtcore.config`` and
``rtcore.scenario`` (resolved YAML, also as attachments), ``rtcore.layout`` (columns),
``rtcore.run`` (rate, gains, options), and at close ``rtcore.summary`` (record count,
gaps, drops, alarms, mode changes, fault detection and accommodation delays, timing
histograms): what ``rtlog info`` reads without decoding a message.

The reading side (``scan``, ``read_log``) walks the file record by record, so a file cut
off by a crash still gives back every complete chunk (the indexed reader needs the
summary at the end of the file).
"""
