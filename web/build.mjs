// Builds the page into src/speech_hand_cli/web/ (committed; installed with speech_hand_cli).
// `npm ci && npm run build` from web/ rebuilds it; nothing is fetched at run time.
import { copyFileSync, mkdirSync } from "node:fs";
import { build } from "esbuild";

const out = new URL("../src/speech_hand_cli/web/", import.meta.url).pathname;
mkdirSync(out, { recursive: true });
await build({
  entryPoints: ["src/main.js"],
  bundle: true,
  minify: true,
  format: "iife",
  target: ["es2020"],
  outfile: `${out}app.js`,
  legalComments: "eof",
  logLevel: "info",
});
copyFileSync("src/index.html", `${out}index.html`);
