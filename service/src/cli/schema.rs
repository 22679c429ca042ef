//! `cleangate schema [--json]`: the wire layout (every field's offset, size and type), for clients in
//! other languages to compare against.

use cleangate_schema::layout_json;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Print the full layout as JSON (default: a short summary).
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let layout = layout_json();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&layout)?);
        return Ok(());
    }
    println!("schema v{}  service {}", layout["schema_version"], layout["service_name_format"].as_str().unwrap_or(""));
    if let Some(types) = layout["types"].as_object() {
        for (name, t) in types {
            println!("{name:<24} size {:>5}  align {}", t["size"], t["align"]);
        }
    }
    Ok(())
}
