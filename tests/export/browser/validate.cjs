// Validate glTF/GLB files with the Khronos glTF-Validator (npm gltf-validator).
// Usage: node validate.cjs FILE.glb [...]; prints one JSON report per line to stdout
// ({"uri", "errors", "warnings", "infos", "hints", "messages": [...]}); exit 0 when all ran.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

async function validate(file) {
  const bytes = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 100,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, data) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(data)));
      }),
  });
  const issues = report.issues;
  return {
    uri: file, errors: issues.numErrors, warnings: issues.numWarnings, infos: issues.numInfos,
    hints: issues.numHints, messages: issues.messages, info: report.info,
  };
}

(async () => {
  for (const file of process.argv.slice(2)) {
    console.log(JSON.stringify(await validate(file)));
  }
})().catch((err) => { console.error(String(err)); process.exit(1); });
