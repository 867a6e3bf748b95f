// Reads MCAP files with @mcap/core, the TypeScript library Foxglove itself reads MCAP with,
// both through its indexed reader (summary, chunk and message indexes) and its stream reader
// (record by record), CRC validation on, and prints one JSON object per file on stdout:
//
//   {file, indexed: {...}, stream: {...}, validation: {...}}
//
// each reader part: ok, error, channels [{id, topic, schema_name, schema_encoding,
// message_encoding, metadata}], schemas [{id, name, encoding}], messages {topic: count},
// frames {topic: CAN frames} (busmap.CanFrameBatch payloads, counted from their headers),
// metadata {name: {key: value}}; the indexed part adds statistics and whether messages came
// in log-time order; the stream part whether the reader saw a complete file (done).
// validation (stream pass): every JSON message parsed and checked with Ajv against its
// channel's JSON Schema, and every foxglove.LocationFix also against the schema Foxglove
// publishes (@foxglove/schemas).
//
// usage: node check.mjs FILE.mcap [FILE.mcap ...]       (tests/test_mcap_js.py runs it)
import { open } from "node:fs/promises";
import { createRequire } from "node:module";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import Ajv from "ajv";

const require = createRequire(import.meta.url);
const foxgloveSchemas = require("@foxglove/schemas/jsonschema");

const BATCH_SCHEMA = "busmap.CanFrameBatch";
const BATCH_MAGIC = "BMCF";
const MAX_ERRORS = 5;
const READ_BYTES = 1 << 20;

const decompressHandlers = await loadDecompressHandlers();
const text = new TextDecoder();

function describeChannels(channels, schemas) {
  return [...channels.values()].map((c) => ({
    id: c.id,
    topic: c.topic,
    schema_name: schemas.get(c.schemaId)?.name ?? null,
    schema_encoding: schemas.get(c.schemaId)?.encoding ?? null,
    message_encoding: c.messageEncoding,
    metadata: Object.fromEntries(c.metadata),
  }));
}

function describeSchemas(schemas) {
  return [...schemas.values()].map((s) => ({ id: s.id, name: s.name, encoding: s.encoding }));
}

/** Frames in one busmap batch payload: magic "BMCF", uint32 n_frames at byte 8. */
function batchFrames(data) {
  if (data.byteLength < 12 || text.decode(data.subarray(0, 4)) !== BATCH_MAGIC) {
    throw new Error(`a ${BATCH_SCHEMA} message without the ${BATCH_MAGIC} header`);
  }
  return new DataView(data.buffer, data.byteOffset, data.byteLength).getUint32(8, true);
}

/** Counts per topic, and CAN frames per topic for busmap batch channels. */
class Tally {
  constructor() {
    this.messages = {};
    this.frames = {};
  }
  add(channel, schema, data) {
    this.messages[channel.topic] = (this.messages[channel.topic] ?? 0) + 1;
    if (schema?.name === BATCH_SCHEMA) {
      this.frames[channel.topic] = (this.frames[channel.topic] ?? 0) + batchFrames(data);
    }
  }
}

async function readIndexed(path) {
  const out = { ok: false, error: null };
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    out.channels = describeChannels(reader.channelsById, reader.schemasById);
    out.schemas = describeSchemas(reader.schemasById);
    const stats = reader.statistics;
    out.statistics = stats && {
      message_count: Number(stats.messageCount),
      channel_message_counts: Object.fromEntries(
        [...stats.channelMessageCounts].map(([id, n]) => [reader.channelsById.get(id)?.topic ?? `#${id}`, Number(n)]),
      ),
    };
    const tally = new Tally();
    let last = -1n;
    out.time_ordered = true;
    for await (const m of reader.readMessages({ validateCrcs: true })) {
      const channel = reader.channelsById.get(m.channelId);
      tally.add(channel, reader.schemasById.get(channel.schemaId), m.data);
      if (m.logTime < last) out.time_ordered = false;
      last = m.logTime;
    }
    out.messages = tally.messages;
    out.frames = tally.frames;
    out.metadata = {};
    for await (const md of reader.readMetadata()) {
      out.metadata[md.name] = { ...(out.metadata[md.name] ?? {}), ...Object.fromEntries(md.metadata) };
    }
    out.ok = true;
  } catch (err) {
    out.error = String(err?.message ?? err);
  } finally {
    await handle.close();
  }
  return out;
}

class Validator {
  constructor() {
    this.ajv = new Ajv({ strict: true, allErrors: false });
    this.official = new Ajv({ strict: false }).compile(foxgloveSchemas.LocationFix);
    this.bySchemaId = new Map();
    this.result = { messages_checked: 0, invalid: 0, schemas_compiled: 0, location_fix_checked: 0,
                    location_fix_invalid: 0, not_json: 0, errors: [] };
  }
  note(what) {
    if (this.result.errors.length < MAX_ERRORS) this.result.errors.push(what);
  }
  compile(schema) {
    if (schema.encoding !== "jsonschema" || this.bySchemaId.has(schema.id)) return;
    try {
      this.bySchemaId.set(schema.id, this.ajv.compile(JSON.parse(text.decode(schema.data))));
      this.result.schemas_compiled += 1;
    } catch (err) {
      this.bySchemaId.set(schema.id, null);
      this.note(`schema ${schema.name}: ${err.message}`);
    }
  }
  check(channel, schema, data) {
    if (channel.messageEncoding !== "json") return;
    let value;
    try {
      value = JSON.parse(text.decode(data));
    } catch (err) {
      this.result.not_json += 1;
      this.note(`${channel.topic}: not JSON: ${err.message}`);
      return;
    }
    const validate = schema && this.bySchemaId.get(schema.id);
    if (!validate) return;
    this.result.messages_checked += 1;
    if (!validate(value)) {
      this.result.invalid += 1;
      this.note(`${channel.topic}: ${this.ajv.errorsText(validate.errors)}`);
    }
    if (schema.name === "foxglove.LocationFix") {
      this.result.location_fix_checked += 1;
      if (!this.official(value)) {
        this.result.location_fix_invalid += 1;
        this.note(`${channel.topic} (@foxglove/schemas): ${this.ajv.errorsText(this.official.errors)}`);
      }
    }
  }
}

async function readStream(path, validator) {
  const out = { ok: false, error: null, done: false };
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  const schemas = new Map();
  const channels = new Map();
  const tally = new Tally();
  const metadata = {};
  const handle = await open(path, "r");
  try {
    const buffer = new Uint8Array(READ_BYTES);
    for (;;) {
      const { bytesRead } = await handle.read(buffer, 0, READ_BYTES, null);
      if (bytesRead === 0) break;
      reader.append(buffer.slice(0, bytesRead));
      for (let r; (r = reader.nextRecord()); ) {
        if (r.type === "Schema") {
          schemas.set(r.id, r);
          validator.compile(r);
        } else if (r.type === "Channel") {
          channels.set(r.id, r);
        } else if (r.type === "Metadata") {
          metadata[r.name] = { ...(metadata[r.name] ?? {}), ...Object.fromEntries(r.metadata) };
        } else if (r.type === "Message") {
          const channel = channels.get(r.channelId);
          if (!channel) throw new Error(`message on channel ${r.channelId}, never defined`);
          const schema = schemas.get(channel.schemaId);
          tally.add(channel, schema, r.data);
          validator.check(channel, schema, r.data);
        }
      }
    }
    out.done = reader.done();
    out.ok = out.done;
    if (!out.done) out.error = `stream ended before the footer (${reader.bytesRemaining()} bytes unparsed)`;
  } catch (err) {
    out.error = String(err?.message ?? err);
  } finally {
    await handle.close();
  }
  out.channels = describeChannels(channels, schemas);
  out.schemas = describeSchemas(schemas);
  out.messages = tally.messages;
  out.frames = tally.frames;
  out.metadata = metadata;
  return out;
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node check.mjs FILE.mcap [FILE.mcap ...]");
  process.exit(2);
}
for (const file of files) {
  const validator = new Validator();
  const indexed = await readIndexed(file);
  const stream = await readStream(file, validator);
  console.log(JSON.stringify({ file, indexed, stream, validation: validator.result }));
}
