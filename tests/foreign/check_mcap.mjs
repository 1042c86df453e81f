// Check tfvs MCAP logs with readers tfvs did not write (run by tests/test_logs.py):
//
// * @mcap/core's stream reader (CRCs validated) with @mcap/support's zstd/lz4 handlers;
// * every protobuf channel: its schema must be a foxglove.* type whose fields (name, number,
//   type, repeated) equal the official definition generated from @foxglove/schemas, and every
//   message must decode with both the file's and the official type to the same object;
// * every JSON channel: every message must validate against the channel's JSON Schema with
//   ajv (draft 2020-12), and the schema must follow the rules of Foxglove's JSON Schema
//   parser (foxglove/mcap, typescript/support/src/parseJsonSchema.ts): one "type" per field,
//   objects with "properties", array items of a scalar or object type.
//
// Usage: node check_mcap.mjs LOG.mcap [...]; prints one JSON summary line per file; exit 1
// with the reasons on stderr if any check fails.

import { readFileSync } from "node:fs";
import { createRequire } from "node:module";

import { McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";
import Ajv2020 from "ajv/dist/2020.js";
import protobuf from "protobufjs";

const require = createRequire(import.meta.url);
const { foxgloveMessageSchemas, foxgloveEnumSchemas, generateProto } = require(
  "@foxglove/schemas/dist/internal/index.js",
);

// ---------------------------------------------------------------- official protobuf types

function officialRoot() {
  const root = new protobuf.Root();
  const common = protobuf.common.get("google/protobuf/timestamp.proto");
  root.addJSON(common.nested);
  root.addJSON(protobuf.common.get("google/protobuf/duration.proto").nested);
  const enums = Object.values(foxgloveEnumSchemas);
  for (const schema of Object.values(foxgloveMessageSchemas)) {
    const nested = enums.filter((e) => e.parentSchemaName === schema.name);
    protobuf.parse(generateProto(schema, nested), root, { keepCase: true });
  }
  root.resolveAll();
  return root;
}

function fieldSignature(type) {
  return Object.values(type.fields)
    .map((f) => `${f.id}:${f.name}:${f.repeated ? "repeated " : ""}${f.resolvedType ? f.resolvedType.fullName : f.type}`)
    .sort();
}

const TO_OBJECT = { longs: String, enums: Number, bytes: String, defaults: false };

// ---------------------------------------------------------------- Foxglove's JSON Schema rules

const SCALARS = new Set(["boolean", "string", "number", "integer"]);

function foxgloveSchemaProblems(schema, path, out) {
  if (schema.type !== "object") {
    out.push(`${path}: "type" must be "object", got ${JSON.stringify(schema.type)}`);
    return out;
  }
  if (schema.properties === null || typeof schema.properties !== "object") {
    out.push(`${path}: an object needs "properties"`);
    return out;
  }
  for (const [name, field] of Object.entries(schema.properties)) {
    const where = `${path}.${name}`;
    if (SCALARS.has(field.type)) continue;
    if (field.type === "object") {
      foxgloveSchemaProblems(field, where, out);
    } else if (field.type === "array") {
      const items = field.items ?? {};
      if (items.type === "object") foxgloveSchemaProblems(items, `${where}[]`, out);
      else if (!SCALARS.has(items.type)) {
        out.push(`${where}: array items of type ${JSON.stringify(items.type)}`);
      }
    } else {
      out.push(`${where}: unsupported type ${JSON.stringify(field.type)}`);
    }
  }
  return out;
}

// ---------------------------------------------------------------- one file

async function checkFile(path, decompressHandlers, official) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(new Uint8Array(readFileSync(path)));
  const ajv = new Ajv2020({ strict: false, allErrors: false });
  const schemas = new Map();
  const channels = new Map();
  const problems = [];
  const counts = {};
  let footer = false;
  for (let rec; (rec = reader.nextRecord()); ) {
    if (rec.type === "Schema") {
      schemas.set(rec.id, rec);
    } else if (rec.type === "Channel") {
      const schema = schemas.get(rec.schemaId);
      const ch = { topic: rec.topic, encoding: rec.messageEncoding, schema };
      if (rec.messageEncoding === "protobuf") {
        const name = schema.name;
        const mine = protobufFromBinaryDescriptor(schema.data).lookupType(name);
        let theirs;
        try {
          theirs = official.lookupType(name);
        } catch {
          problems.push(`${rec.topic}: ${name} is not an official Foxglove schema`);
        }
        if (theirs !== undefined) {
          const a = fieldSignature(mine).join(", ");
          const b = fieldSignature(theirs).join(", ");
          if (a !== b) problems.push(`${rec.topic}: ${name} fields differ from the official ones:\n  ${a}\n  ${b}`);
        }
        Object.assign(ch, { mine, theirs });
      } else if (rec.messageEncoding === "json") {
        const text = new TextDecoder().decode(schema.data);
        const js = JSON.parse(text);
        foxgloveSchemaProblems(js, `${rec.topic} (${schema.name})`, problems);
        ch.validate = ajv.compile(js);
      } else {
        problems.push(`${rec.topic}: unexpected message encoding ${rec.messageEncoding}`);
      }
      channels.set(rec.id, ch);
    } else if (rec.type === "Message") {
      const ch = channels.get(rec.channelId);
      counts[ch.topic] = (counts[ch.topic] ?? 0) + 1;
      if (ch.encoding === "protobuf") {
        const a = ch.mine.toObject(ch.mine.decode(rec.data), TO_OBJECT);
        if (ch.theirs !== undefined) {
          const msg = ch.theirs.decode(rec.data);
          const err = ch.theirs.verify(msg);
          if (err) problems.push(`${ch.topic} at ${rec.logTime}: ${err}`);
          const b = ch.theirs.toObject(msg, TO_OBJECT);
          if (JSON.stringify(a) !== JSON.stringify(b)) {
            problems.push(`${ch.topic} at ${rec.logTime}: decodes differently with the official type`);
          }
        }
      } else if (ch.encoding === "json") {
        const value = JSON.parse(new TextDecoder().decode(rec.data));
        if (!ch.validate(value)) {
          problems.push(`${ch.topic} at ${rec.logTime}: ${ajv.errorsText(ch.validate.errors)}`);
        }
      }
    } else if (rec.type === "Footer") {
      footer = true;
    }
  }
  if (!reader.done() || !footer) problems.push("the file does not end in a footer");
  return { path, counts, problems };
}

const paths = process.argv.slice(2);
if (paths.length === 0) {
  console.error("usage: node check_mcap.mjs LOG.mcap [...]");
  process.exit(2);
}
const handlers = await loadDecompressHandlers();
const official = officialRoot();
let failed = false;
for (const path of paths) {
  const { counts, problems } = await checkFile(path, handlers, official);
  console.log(JSON.stringify({ path, counts, problems: problems.length }));
  for (const p of problems.slice(0, 20)) console.error(`${path}: ${p}`);
  failed ||= problems.length > 0;
}
process.exit(failed ? 1 : 0);
