// Reads an MCAP recording the way Foxglove does: @mcap/core's indexed reader (chunk and
// message indexes), @foxglove/rosmsg2-serialization for CDR messages, JSON.parse for the
// others. Prints one JSON line: per topic the message count and, for /joint_samples, the
// JavaScript type of every field of every message and the samples of each step.
import { McapIndexedReader } from "@mcap/core";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import lz4 from "lz4js";
import fs from "node:fs";

const buf = fs.readFileSync(process.argv[2]);
const readable = {
  size: async () => BigInt(buf.length),
  read: async (offset, length) =>
    new Uint8Array(buf.buffer, buf.byteOffset + Number(offset), Number(length)),
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { lz4: (data, size) => Uint8Array.from(lz4.decompress(data, Number(size))) },
});
const decoders = new Map();
const out = { topics: {}, fieldTypes: {}, samplesPerStep: {}, firstSample: null };
for await (const m of reader.readMessages()) {
  const channel = reader.channelsById.get(m.channelId);
  const schema = reader.schemasById.get(channel.schemaId);
  out.topics[channel.topic] = (out.topics[channel.topic] ?? 0) + 1;
  if (channel.messageEncoding !== "cdr") {
    JSON.parse(new TextDecoder().decode(m.data));
    continue;
  }
  if (!decoders.has(schema.id)) {
    const definition = parse(new TextDecoder().decode(schema.data), { ros2: true });
    decoders.set(schema.id, new MessageReader(definition));
  }
  const sample = decoders.get(schema.id).readMessage(m.data);
  for (const [key, value] of Object.entries(sample)) {
    (out.fieldTypes[key] ??= new Set()).add(typeof value);
  }
  out.samplesPerStep[sample.step] = (out.samplesPerStep[sample.step] ?? 0) + 1;
  out.firstSample ??= { logTime: m.logTime.toString(), ...sample };
}
for (const key of Object.keys(out.fieldTypes)) out.fieldTypes[key] = [...out.fieldTypes[key]];
console.log(JSON.stringify(out));
