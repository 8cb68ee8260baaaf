// Reads an MCAP log as the Foxglove app does: @mcap/core's indexed reader (zstd and lz4 through
// Foxglove's wasm decompressors), each channel's ros2msg schema parsed by @foxglove/rosmsg and
// every message decoded by @foxglove/rosmsg2-serialization. Prints one JSON object:
// {topics: {topic: {messages, schema, encoding, errors, first}}, errors: [...]}.
// Usage: node read_log.mjs LOG.mcap
import { readFile } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { parse as parseMessageDefinition } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import { plain } from "./plain.mjs";
import zstd from "@foxglove/wasm-zstd";
import lz4 from "@foxglove/wasm-lz4";

const path = process.argv[2];
const bytes = new Uint8Array(await readFile(path));
const readable = {
  size: async () => BigInt(bytes.byteLength),
  read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
};
await zstd.isLoaded;
await lz4.isLoaded;
const decompressHandlers = {
  zstd: (data, size) => zstd.decompress(data, Number(size)),
  lz4: (data, size) => lz4(data, Number(size)),
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });


const out = { topics: {}, errors: [] };
const readers = new Map();
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  const t = (out.topics[ch.topic] = { messages: 0, schema: schema?.name, encoding: ch.messageEncoding, errors: 0, first: null, last: null, log_time_first: null });
  try {
    if (ch.messageEncoding !== "cdr" || schema?.encoding !== "ros2msg") throw new Error(`not cdr/ros2msg: ${ch.messageEncoding}/${schema?.encoding}`);
    const defs = parseMessageDefinition(new TextDecoder().decode(schema.data), { ros2: true });
    readers.set(id, new MessageReader(defs));
  } catch (err) {
    out.errors.push(`${ch.topic}: schema: ${err.message}`);
  }
}
for await (const msg of reader.readMessages()) {
  const ch = reader.channelsById.get(msg.channelId);
  const t = out.topics[ch.topic];
  t.messages += 1;
  const r = readers.get(msg.channelId);
  if (!r) { t.errors += 1; continue; }
  try {
    const m = r.readMessage(msg.data);
    if (t.first === null) { t.first = plain(m); t.log_time_first = Number(msg.logTime); }
    t.last = plain(m);
  } catch (err) {
    t.errors += 1;
    if (out.errors.length < 20) out.errors.push(`${ch.topic}: message ${t.messages}: ${err.message}`);
  }
}
out.statistics_messages = reader.statistics ? Number(reader.statistics.messageCount) : null;
console.log(JSON.stringify(out));
