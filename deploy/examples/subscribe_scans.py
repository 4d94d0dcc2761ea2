import json
import sys

import pyarrow as pa
import zenoh

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps(sys.argv[1:2] or ["tcp/127.0.0.1:7447"]))
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as session:
    subscriber = session.declare_subscriber("errxfer/corrected_scan/**")
    for sample in subscriber:
        if str(sample.encoding) != "application/vnd.apache.arrow.stream":
            continue  # a JSON scan: json.loads(sample.payload.to_bytes())
        table = pa.ipc.open_stream(sample.payload.to_bytes()).read_all()
        meta = table.schema.metadata  # the scan's sensor_id and scan, beside its columns
        ranges = table.column("range_m").to_numpy()
        status = table.column("status").to_pylist()
        print(
            meta[b"sensor_id"].decode(),
            meta[b"scan"].decode(),
            len(ranges),
            status[0],
            round(float(ranges.mean()), 1),
            flush=True,
        )
