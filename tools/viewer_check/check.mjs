// Reads stlstm run logs the way Foxglove Studio does, with code no one here wrote:
//
// - @mcap/core's McapIndexedReader (what Foxglove and Lichtblick open a local .mcap with): magic,
//   footer, summary, chunk indexes, CRCs, every chunk decompressed (@mcap/support's handlers);
// - Foxglove Studio's own parseJsonSchema (@foxglove/studio-base 1.48.0, the function as shipped
//   in its bundle) on every jsonschema schema, and every JSON message checked against the
//   datatypes it gives (a float64 field must hold a number, exact: an integer below 2**53; a
//   uint32 one -- an enum of oneOf constants -- an integer in 0..2**32-1; a string field a
//   string...), and every schema's enum constants listed (``enums``);
// - protobufjs on every protobuf schema (FileDescriptorSet -> Root, as Foxglove does), decoding
//   every message with it.
//
//   node tools/viewer_check/check.mjs LOG.mcap [MORE.mcap...]
//
// Prints one JSON object per file ({file, ok, topics: {topic: count}, schemas, problems}); exits
// 0 when every file is fine, 1 when one is not, 2 on bad usage.
import { readFileSync, readdirSync } from "node:fs";
import { open } from "node:fs/promises";
import { createRequire } from "node:module";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const require = createRequire(import.meta.url);
const here = dirname(fileURLToPath(import.meta.url));
const { McapIndexedReader } = require("@mcap/core");
const { FileHandleReadable } = require("@mcap/nodejs");
const { loadDecompressHandlers } = require("@mcap/support");
const protobufjs = require("protobufjs");
const { FileDescriptorSet } = require("protobufjs/ext/descriptor");
const base64 = require("@protobufjs/base64");

/** Foxglove Studio's parseJsonSchema, taken verbatim from the studio-base bundle. */
function loadParseJsonSchema() {
  const assets = join(here, "node_modules", "@foxglove", "studio-base", "assets");
  const start = "function parseJsonSchema(rootJsonSchema, rootTypeName)";
  for (const name of readdirSync(assets).filter((n) => n.endsWith(".js"))) {
    const text = readFileSync(join(assets, name), "utf8");
    const i = text.indexOf(start);
    if (i < 0) continue;
    const end = text.indexOf("\n// EXTERNAL MODULE", i);
    const body = text.slice(i, end);
    // eslint-disable-next-line no-new-func
    return new Function("base64", `${body}\nreturn parseJsonSchema;`)(base64);
  }
  throw new Error(`parseJsonSchema not found in ${assets}`);
}

const parseJsonSchema = loadParseJsonSchema();

/** Problems of one decoded JSON value against the datatypes parseJsonSchema gave. */
function checkValue(value, typeName, datatypes, path, problems) {
  const def = datatypes.get(typeName);
  for (const field of def.definitions) {
    if (field.isConstant) continue;
    const v = value[field.name];
    if (v === undefined) continue; // an absent field: the schema's way of "no value"
    const where = `${path}.${field.name}`;
    const items = field.isArray ? v : [v];
    if (field.isArray && !Array.isArray(v)) {
      problems.push(`${where}: expected an array, found ${JSON.stringify(v)}`);
      continue;
    }
    for (const item of items) {
      const ok =
        field.isComplex ? typeof item === "object" && item !== null
          : field.type === "float64" || field.type === "uint32" ? typeof item === "number"
          : field.type === "bool" ? typeof item === "boolean"
          : field.type === "string" ? typeof item === "string"
          : field.type === "uint8" ? item instanceof Uint8Array || typeof item === "number"
          : false;
      const fits =
        !ok || field.isComplex ? true
          : field.type === "uint32" ? Number.isInteger(item) && item >= 0 && item <= 0xffffffff
          : field.type === "float64" ? Number.isFinite(item) &&
            (!Number.isInteger(item) || Math.abs(item) <= Number.MAX_SAFE_INTEGER)
          : true;
      if (!ok) {
        problems.push(`${where}: ${field.type} expected, found ${JSON.stringify(item)}`);
      } else if (!fits) {
        problems.push(`${where}: ${JSON.stringify(item)} does not fit ${field.type}`);
      } else if (field.isComplex) {
        checkValue(item, field.type, datatypes, where, problems);
      }
    }
  }
}

async function checkFile(file) {
  const problems = [];
  const topics = {};
  const schemas = {};
  const enums = {};
  const handle = await open(file, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers: await loadDecompressHandlers(),
    });
    const decoders = new Map(); // channel id -> (data) => value
    for (const [id, channel] of reader.channelsById) {
      const schema = reader.schemasById.get(channel.schemaId);
      const name = schema ? schema.name : "";
      try {
        if (schema && schema.encoding === "jsonschema") {
          const parsed = parseJsonSchema(JSON.parse(new TextDecoder().decode(schema.data)), name);
          schemas[name] = "parsed by Foxglove's parseJsonSchema";
          for (const [typeName, def] of parsed.datatypes) {
            for (const field of def.definitions) {
              if (field.isConstant) enums[`${typeName}.${field.name}`] = field.value;
            }
          }
          decoders.set(id, (data) => {
            const value = parsed.postprocessValue(JSON.parse(new TextDecoder().decode(data)));
            const before = problems.length;
            checkValue(value, name, parsed.datatypes, channel.topic, problems);
            if (problems.length - before > 5) problems.splice(before + 5);
            return value;
          });
        } else if (schema && schema.encoding === "protobuf") {
          const root = protobufjs.Root.fromDescriptor(FileDescriptorSet.decode(schema.data));
          const type = root.lookupType(name);
          schemas[name] = "protobuf, loaded by protobufjs";
          decoders.set(id, (data) => type.decode(data));
        } else {
          problems.push(`${channel.topic}: schema encoding ${schema?.encoding} not checked`);
        }
      } catch (err) {
        problems.push(`${channel.topic}: schema ${name}: ${err.message}`);
      }
    }
    let lastLogTime;
    for await (const message of reader.readMessages()) {
      const channel = reader.channelsById.get(message.channelId);
      topics[channel.topic] = (topics[channel.topic] ?? 0) + 1;
      if (lastLogTime !== undefined && message.logTime < lastLogTime) {
        problems.push(`${channel.topic}: log time goes back in log-time order reading`);
      }
      lastLogTime = message.logTime;
      const decode = decoders.get(message.channelId);
      if (decode === undefined) continue;
      try {
        decode(message.data);
      } catch (err) {
        if (problems.length < 50) problems.push(`${channel.topic}: ${err.message}`);
      }
    }
    const stats = reader.statistics;
    if (stats && Number(stats.messageCount) !== Object.values(topics).reduce((a, b) => a + b, 0)) {
      problems.push(`statistics say ${stats.messageCount} messages, read ${JSON.stringify(topics)}`);
    }
  } catch (err) {
    problems.push(`cannot read: ${err.message}`);
  } finally {
    await handle.close();
  }
  return { file, ok: problems.length === 0, topics, schemas, enums, problems };
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node tools/viewer_check/check.mjs LOG.mcap [MORE.mcap...]");
  process.exit(2);
}
let allOk = true;
for (const file of files) {
  const result = await checkFile(file);
  allOk &&= result.ok;
  console.log(JSON.stringify(result));
}
process.exit(allOk ? 0 : 1);
