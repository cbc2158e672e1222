// Reads an MCAP file with Foxglove's @mcap/core (no hilbench code): every record in
// order with CRCs checked, then through the summary indexes. Prints counts as JSON.
// Used by tests/test_telemetry_writer.py.
const fs = require("fs");
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const lz4 = require("lz4js");
const buf = fs.readFileSync(process.argv[2]);
const decompressHandlers = { lz4: (b, size) => lz4.decompress(b, Number(size)) };
(async () => {
  const stream = new McapStreamReader({ validateCrcs: true, decompressHandlers });
  stream.append(buf);
  const topics = {}, counts = {};
  let rec, metadata = 0, attachments = 0, footer = false;
  while ((rec = stream.nextRecord())) {
    if (rec.type === "Channel") topics[rec.id] = rec.topic;
    else if (rec.type === "Message") counts[topics[rec.channelId]] = (counts[topics[rec.channelId]] || 0) + 1;
    else if (rec.type === "Metadata") metadata++;
    else if (rec.type === "Attachment") attachments++;
    else if (rec.type === "Footer") footer = true;
  }
  const readable = { size: async () => BigInt(buf.length),
                     read: async (o, s) => buf.subarray(Number(o), Number(o + s)) };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const indexed = {};
  let last = -1n, ordered = true;
  for await (const m of reader.readMessages()) {
    const t = reader.channelsById.get(m.channelId).topic;
    indexed[t] = (indexed[t] || 0) + 1;
    if (m.logTime < last) ordered = false;
    last = m.logTime;
  }
  console.log(JSON.stringify({ stream: counts, indexed, ordered, metadata, attachments, footer,
    statistics: reader.statistics ? Number(reader.statistics.messageCount) : null }));
})().catch((e) => { console.error(e.stack || String(e)); process.exit(1); });
